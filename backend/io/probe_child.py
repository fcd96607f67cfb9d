"""The child process of :mod:`backend.io.probe`: touches the HDF5 metadata of the files it is sent.

A byte flipped in an HDF5 file can make the library loop forever inside one call while it holds
the GIL (seen: the size field of a stored text attribute), so no thread of the reading process
can time it out. This child does, for each file named on stdin, everything at the HDF5 level that
the readers do before they read features: open the file, read every root attribute, follow every
hard link of the root and of its groups (one level), read each dataset's shape, dtype, layout,
filters, external storage, virtual flag and attributes, walk its chunk index, and read the data
of every dataset of at most ``DATA_CAP`` bytes (labels, indices, ids of a small map). A
failure of any one step is caught and the walk goes on, so every step has run when the file is
answered. Soft and external links, external storage and virtual datasets are not followed (the
readers refuse them; a FIFO behind one would block). It answers one JSON line per file,
``{"ok": true}``, and the parent kills it if the answer does not come in time.

Run as a script (``python -I probe_child.py``, by file path): it imports only the standard
library, numpy and h5py, because importing ``backend`` loads torch (1.7 s per start).
"""

from __future__ import annotations

import json
import os
import stat
import sys

import h5py
import numpy as np

DATA_CAP = 16 << 20  # bytes of one dataset read in full
MAX_OBJECTS = 2000  # links walked per file (the readers look at a handful)


def _try(fn) -> None:
    try:
        fn()
    except Exception:  # noqa: BLE001 - a damaged file may fail anywhere; the walk goes on
        pass


def _attrs(obj) -> None:
    def read_all():
        for name in list(obj.attrs):
            _try(lambda: obj.attrs[name])

    _try(read_all)


def _dataset(ds: h5py.Dataset) -> None:
    _try(lambda: (ds.shape, ds.dtype, ds.chunks, ds.compression, ds.fillvalue))
    if ds.is_virtual or ds.external:  # data in other files: never read (the readers refuse them)
        return
    _attrs(ds)
    _try(lambda: ds.id.get_create_plist().get_layout())
    nbytes = int(np.prod(ds.shape or (), dtype=np.float64)) * ds.dtype.itemsize
    if ds.chunks is not None:
        _try(lambda: ds.id.get_num_chunks())
        _try(lambda: ds.id.get_chunk_info(0))
    if 0 < nbytes <= DATA_CAP:
        _try(lambda: ds[()])


def _group(g: h5py.Group, depth: int, budget: list[int]) -> None:
    _attrs(g)
    names: list[str] = []
    _try(lambda: names.extend(g.keys()))
    for name in names:
        if budget[0] <= 0:
            return
        budget[0] -= 1
        link = None
        try:
            link = g.get(name, getlink=True)
        except Exception:  # noqa: BLE001
            continue
        if not isinstance(link, h5py.HardLink):
            continue
        try:
            obj = g[name]
        except Exception:  # noqa: BLE001
            continue
        if isinstance(obj, h5py.Dataset):
            _dataset(obj)
        elif isinstance(obj, h5py.Group) and depth > 0:
            _group(obj, depth - 1, budget)


def touch(path: str) -> None:
    """Every metadata step of the readers on ``path`` (a regular file; anything else is left alone)."""
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        return
    with h5py.File(path, "r") as h:
        _group(h, 1, [MAX_OBJECTS])


def _die_with_parent() -> None:
    """Linux: SIGKILL this child when its parent dies (a child stuck in a loop would spin on)."""
    try:
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() == 1:  # the parent died before prctl
        sys.exit(0)


def main() -> None:
    _die_with_parent()
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # anything the library prints goes to stderr, never into the answers
    out.write("ready\n")
    for line in sys.stdin:
        path = json.loads(line)["path"]
        try:
            touch(path)
            answer = {"ok": True}
        except Exception as e:  # noqa: BLE001 - the parent's own reader gives the message
            answer = {"ok": True, "note": f"{e.__class__.__name__}: {e}"[:200]}
        out.write(json.dumps(answer) + "\n")


if __name__ == "__main__":
    main()
