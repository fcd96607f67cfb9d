"""Open an unseen HDF5 file in a killable child first (issue 12 §3: never a hang).

One flipped byte in an HDF5 file can make the library loop forever inside an attribute read
while it holds the GIL (h5py 3.x on HDF5 2.0: the size field of a stored text attribute), so a
thread timeout cannot stop it, nor SIGTERM the server that called it. :func:`probe` therefore
lets a child process touch the file's metadata first (every step the readers take before the
features: ``backend/io/probe_child.py`` says which) and kills it if it does not answer within
``timeout`` seconds; the file is then refused with one line, and the reader in this process
never opens it. A file whose child answers is read as usual (the reader gives its own message
for anything else that is wrong).

- One child serves every probe of the process (started on first use, about 0.3 s: it imports
  only numpy and h5py), restarted after it was killed or crashed.
- Results are cached by (device, inode, size, mtime_ns): each file is probed once; a file
  replaced or rewritten is probed again.
- Files that are not regular (the readers refuse them without opening) and files without an
  HDF5 signature (``.pth``, ``.npy``, ``.npz``: no HDF5 code reads them) are not sent.
"""

from __future__ import annotations

import atexit
import json
import os
import select
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

from ..errors import LSMError

__all__ = ["probe", "probe_timeout", "DEFAULT_TIMEOUT", "is_hdf5"]

DEFAULT_TIMEOUT = 15.0  # s per file (env LSM_PROBE_TIMEOUT); a healthy map answers in milliseconds
START_TIMEOUT = 120.0  # s for the child to start (it imports numpy and h5py; slow on a busy machine)
CHILD = Path(__file__).with_name("probe_child.py")
SIGNATURE = b"\x89HDF\r\n\x1a\n"


def is_hdf5(path: str | Path, size: int | None = None) -> bool:
    """Whether ``path`` (a regular file) has the HDF5 signature where the library looks for it:
    offset 0, 512, 1024, 2048, ... (a user block before the superblock)."""
    size = os.path.getsize(path) if size is None else size
    with open(path, "rb") as f:
        off = 0
        while off + len(SIGNATURE) <= size:
            f.seek(off)
            if f.read(len(SIGNATURE)) == SIGNATURE:
                return True
            off = 512 if off == 0 else off * 2
    return False


class _Prober:
    """The child process and the cache of answers (one per process; a lock serialises probes)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._proc: subprocess.Popen | None = None
        self._cache: dict[tuple[int, int, int, int], str | None] = {}

    def probe(self, path: Path, timeout: float) -> None:
        try:
            st = os.stat(path)
        except OSError:
            return  # missing or unreadable: the reader says so
        if not stat.S_ISREG(st.st_mode):
            return  # a FIFO or device: the reader refuses it without opening it
        key = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
        with self._lock:
            if key not in self._cache:
                try:
                    hdf5 = is_hdf5(path, st.st_size)
                except OSError:
                    return
                self._cache[key] = self._ask(path, timeout) if hdf5 else None
            problem = self._cache[key]
        if problem:
            raise LSMError(problem, path=path)

    def _start(self) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-I", str(CHILD)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, close_fds=True)
        if self._readline(proc, START_TIMEOUT) != b"ready":
            self._kill(proc)
            raise LSMError(f"the HDF5 probe process ({CHILD.name}) did not start within {START_TIMEOUT:g} s",
                           status=503)
        return proc

    @staticmethod
    def _readline(proc: subprocess.Popen, timeout: float) -> bytes | None:
        """One line from the child, or None if it sent none within ``timeout`` (or died)."""
        fd = proc.stdout.fileno()
        deadline = time.monotonic() + timeout
        buf = b""
        while not buf.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                return None
            chunk = os.read(fd, 4096)
            if not chunk:
                return None
            buf += chunk
        return buf.strip()

    @staticmethod
    def _kill(proc: subprocess.Popen) -> None:
        proc.kill()
        proc.wait()
        for f in (proc.stdin, proc.stdout):
            try:
                f.close()
            except OSError:
                pass

    def _ask(self, path: Path, timeout: float) -> str | None:
        """None if the child got through the file in time, else the one-line reason."""
        request = (json.dumps({"path": os.fspath(path.resolve())}) + "\n").encode()
        for attempt in range(2):
            if self._proc is None or self._proc.poll() is not None:
                self._proc = self._start()
            proc = self._proc
            try:
                proc.stdin.write(request)
                proc.stdin.flush()
                break
            except OSError:  # the child died since the last probe (killed from outside): a new one, once
                self._kill(proc)
                self._proc = None
        else:
            raise LSMError("the HDF5 probe process exits as soon as it starts", status=503)
        answer = self._readline(proc, timeout)
        if answer is not None:
            return None
        code = proc.poll()
        self._kill(proc)
        self._proc = None
        if code is not None and code < 0:
            return f"the HDF5 library crashed opening the file (signal {-code}); corrupt HDF5 metadata?"
        return f"did not open within {timeout:g} s (corrupt HDF5 metadata?)"

    def close(self) -> None:
        with self._lock:
            if self._proc is not None:
                self._kill(self._proc)
                self._proc = None


_PROBER = _Prober()
atexit.register(_PROBER.close)


def probe_timeout() -> float:
    """Seconds a file may take to open: env ``LSM_PROBE_TIMEOUT``, default :data:`DEFAULT_TIMEOUT`."""
    raw = os.environ.get("LSM_PROBE_TIMEOUT", "").strip()
    if not raw:
        return DEFAULT_TIMEOUT
    try:
        v = float(raw)
    except ValueError:
        v = float("nan")
    if not v > 0:
        raise LSMError(f"expected a positive number of seconds, got {raw!r}", field="LSM_PROBE_TIMEOUT")
    return v


def probe(path: str | Path, *, timeout: float | None = None) -> Path:
    """``path`` as a Path once a child process has opened it within ``timeout`` seconds (default
    :func:`probe_timeout`); else :class:`LSMError` naming the file. Cheap after the first call for
    the same file content."""
    path = Path(path)
    _PROBER.probe(path, probe_timeout() if timeout is None else float(timeout))
    return path
