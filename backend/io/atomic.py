"""Atomic file writes: write to a temporary name in the target folder, then rename.

Every writer of the project goes through here (maps, exports, query outputs, reports, samples,
eval results), so the rules live once:

- the output path is checked before anything is created: a directory, a parent that is a file or
  cannot be made, an unwritable folder are one :class:`LSMError` line naming the path;
- results follow the umask (a temporary file is made 0600; it gets ``0o666 & ~umask`` before the
  rename), as colleagues on a shared machine expect;
- temporary names carry the writer's pid, ``.{name}.{pid}.{random}.tmp[suffix]``: the next write of
  the same target removes the temporary files (and staging folders) a killed writer left, when that
  pid is no longer alive. They start with a dot and end in ``.tmp`` (or the writer's own suffix after
  it), so no reader or catalogue of ``*.lsm.h5`` files picks one up as a result;
- ``no_clobber=True`` publishes with ``os.link`` (fails if the target exists: 409), never a check
  then a write; on a file system without hard links with ``renameat2(RENAME_NOREPLACE)``;
- per-user caches live in :func:`user_cache_dir`, in folders only the user can write
  (:func:`private_dir`), never in a predictable shared temporary path.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Iterator

from ..userdirs import private_dir, user_cache_dir  # noqa: F401  (re-exported: the writers' one module)

from ..errors import LSMError

__all__ = ["atomic_path", "write_bytes_atomic", "write_text_atomic", "check_target", "make_temp",
           "remove_stale_temps", "follow_umask", "current_umask", "user_cache_dir", "private_dir"]

# mkstemp / mkdtemp random part: 8 characters of [a-z0-9_]
_TEMP_RE = r"\.{name}\.(\d+)\.[a-z0-9_]{{8}}\.tmp(?:\.[A-Za-z0-9]+)?"


def current_umask() -> int:
    """The process umask, read without changing it (``os.umask`` can only be read by setting it,
    which would briefly give other threads' new files mode 0666/0777)."""
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    mask = os.umask(0o077)  # no /proc: the brief window is restrictive, never permissive
    os.umask(mask)
    return mask


def follow_umask(path: str | Path, *, directory: bool = False) -> None:
    """Give a temporary file (0600) or folder (0700) the mode a plain ``open``/``mkdir`` would have."""
    os.chmod(path, (0o777 if directory else 0o666) & ~current_umask())


def _why(e: OSError) -> str:
    return e.strerror or e.__class__.__name__


def check_target(target: str | Path, *, field: str | None = None, directory: bool = False,
                 make: bool = False, probe: bool = False) -> Path:
    """Check that ``target`` can be written (made a file, or with ``directory`` a folder) and make
    its parent folder (``make``: and the folder ``target`` itself); returns ``target`` as a Path.
    Messages name ``target`` (the server shows its file name only) and no other path.
    ``probe``: also create and remove a temporary file where the output will be made (permission
    bits do not tell everything: root, read-only mounts, sysfs); commands use it to fail before
    their work, not after it. Raises one LSMError line naming the path."""
    target = Path(target)
    if not target.name or target.name in (".", ".."):
        raise LSMError("expected a file name, got a folder", path=target, field=field)
    if directory:
        if target.exists() and not target.is_dir():
            raise LSMError("expected a folder, but a file of that name exists", path=target, field=field)
    elif target.is_dir():
        raise LSMError("is a directory; expected a file name", path=target, field=field)
    parent = target.parent
    for p in (parent, *parent.parents):  # the first existing ancestor must be a folder
        if p.exists():
            if not p.is_dir():
                raise LSMError(f"cannot make its folder: {p.name} is a file", path=target, field=field)
            break
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise LSMError(f"cannot make its folder ({_why(e)})", path=target, field=field) from None
    if directory and make:
        try:
            target.mkdir(exist_ok=True)
        except OSError as e:
            raise LSMError(f"cannot make the folder ({_why(e)})", path=target, field=field) from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise LSMError("cannot write in its folder (not writable)", path=target, field=field)
    if probe:
        where = target if directory and make else parent
        try:  # an unnamed file (O_TMPFILE) where supported: a kill leaves nothing behind
            tempfile.TemporaryFile(prefix=f".{target.name}.{os.getpid()}.", suffix=".tmp", dir=where).close()
        except OSError as e:
            raise LSMError(f"cannot write in {'it' if where == target else 'its folder'} ({_why(e)})", path=target,
                           field=field) from None
    return target


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: another user's live process
        return True
    return True


def remove_stale_temps(target: str | Path) -> list[Path]:
    """Remove the temporary files and staging folders of ``target`` whose writer's pid is gone
    (a killed or crashed writer); never this process's nor a live one's. Returns what was removed."""
    target = Path(target)
    pat = re.compile(_TEMP_RE.format(name=re.escape(target.name)))
    removed: list[Path] = []
    if os.name != "posix":  # os.kill(pid, 0) probes a pid only on POSIX (on Windows it would kill)
        return removed
    try:
        entries = list(os.scandir(target.parent))
    except OSError:
        return removed
    for ent in entries:
        m = pat.fullmatch(ent.name)
        if not m:
            continue
        pid = int(m.group(1))
        if pid == os.getpid() or _alive(pid):
            continue
        p = Path(ent.path)
        with contextlib.suppress(OSError):
            if ent.is_dir(follow_symlinks=False):
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
    return removed


def make_temp(target: str | Path, suffix: str = "", *, directory: bool = False, field: str | None = None) -> Path:
    """Check ``target``, remove stale temporaries of it, and create a private temporary file (or
    folder) beside it named ``.{name}.{pid}.{random}.tmp{suffix}``."""
    target = check_target(target, field=field, directory=directory)
    remove_stale_temps(target)
    prefix, end = f".{target.name}.{os.getpid()}.", ".tmp" + suffix
    try:
        if directory:
            return Path(tempfile.mkdtemp(prefix=prefix, suffix=end, dir=target.parent))
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=end, dir=target.parent)
        os.close(fd)
        return Path(tmp)
    except OSError as e:
        raise LSMError(f"cannot write in its folder ({_why(e)})", path=target, field=field) from None


_RENAME_NOREPLACE = 1  # linux/fs.h


def _rename_noreplace(tmp: Path, target: Path, *, field: str | None) -> bool:
    """Rename ``tmp`` onto ``target`` only if ``target`` does not exist, atomically (Linux
    ``renameat2(RENAME_NOREPLACE)``, for file systems without hard links): True when done, False
    where the call or the flag is not supported (then the caller falls back)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd = -100
    if fn(at_fdcwd, os.fsencode(tmp), at_fdcwd, os.fsencode(target), _RENAME_NOREPLACE) == 0:
        return True
    err = ctypes.get_errno()
    if err == errno.EEXIST:
        raise LSMError("already exists; choose another name or allow overwriting", path=target.name,
                       field=field, status=409)
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(target))


def _publish(tmp: Path, target: Path, *, no_clobber: bool, field: str | None) -> None:
    if not no_clobber:
        os.replace(tmp, target)
        return
    try:
        os.link(tmp, target)  # atomic: fails if the target exists, even if it appeared a moment ago
    except FileExistsError:
        raise LSMError("already exists; choose another name or allow overwriting", path=target.name,
                       field=field, status=409) from None
    except OSError as e:
        if e.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
            raise
        if _rename_noreplace(tmp, target, field=field):
            return
        try:  # neither hard links nor renameat2: reserve the name exclusively (briefly empty), then replace it
            os.close(os.open(target, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
        except FileExistsError:
            raise LSMError("already exists; choose another name or allow overwriting", path=target.name,
                           field=field, status=409) from None
        os.replace(tmp, target)
        return
    tmp.unlink()


@contextlib.contextmanager
def atomic_path(target: str | Path, suffix: str = "", *, no_clobber: bool = False,
                field: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; on success rename it onto ``target``.

    The path is checked first (:func:`check_target`); stale temporaries of ``target`` are removed.
    On any exception (including KeyboardInterrupt) the temporary file is removed and ``target`` is
    left untouched, so no partial file is ever visible under the real name. The result gets the
    umask's mode. ``no_clobber``: refuse (LSMError, status 409) if ``target`` exists when published.
    ``field`` names the option in error messages (e.g. ``--out``).
    """
    target = Path(target)
    tmp_path = make_temp(target, suffix, field=field)
    try:
        yield tmp_path
        follow_umask(tmp_path)
        _publish(tmp_path, target, no_clobber=no_clobber, field=field)
    except OSError as e:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EISDIR, errno.ENOTDIR):
            raise LSMError(f"cannot write ({_why(e)})", path=target, field=field) from None
        raise
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def write_bytes_atomic(target: str | Path, data: bytes, *, no_clobber: bool = False,
                       field: str | None = None) -> Path:
    """Write ``data`` to ``target`` atomically (see :func:`atomic_path`); returns the path."""
    with atomic_path(target, no_clobber=no_clobber, field=field) as tmp:
        tmp.write_bytes(data)
    return Path(target)


def write_text_atomic(target: str | Path, text: str, *, no_clobber: bool = False,
                      field: str | None = None) -> Path:
    """Write ``text`` as UTF-8 to ``target`` atomically (see :func:`atomic_path`); returns the path."""
    return write_bytes_atomic(target, text.encode("utf-8"), no_clobber=no_clobber, field=field)
