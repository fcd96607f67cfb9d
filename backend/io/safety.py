"""What every reader checks before it opens or allocates anything (issue 12 §1-§2).

Files come from other people's pipelines, so a reader accepts only:

- a regular file (``os.stat`` + ``S_ISREG`` before opening: a FIFO is never opened, it would block);
- HDF5 datasets stored inside the file itself: reached by a hard link (no soft or external link),
  without external storage (``Dataset.external``), not virtual, with a contiguous, chunked or
  compact layout. Anything else could make the file serve bytes of another file (``/etc/passwd``)
  or block on a FIFO;
- declared sizes that can be paid for: a contiguous uncompressed dataset cannot hold more bytes
  than the file has, and whatever is decompressed or derived from a dataset must fit the memory
  budget (env ``LSM_MEMORY_BUDGET`` bytes, default 8 GiB).

Each refusal is one :class:`LSMError` line naming the file and the field.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from ..errors import LSMError
from ..files import regular_file  # noqa: F401  (re-exported)
from ..limits import DEFAULT_BUDGET, _gib, check_budget, memory_budget  # noqa: F401  (re-exported)

__all__ = ["regular_file", "memory_budget", "check_budget", "stored_dataset", "native_dtype", "DEFAULT_BUDGET"]

_LAYOUTS = {h5py.h5d.CONTIGUOUS: "contiguous", h5py.h5d.CHUNKED: "chunked", h5py.h5d.COMPACT: "compact"}


def _declared_bytes(ds: h5py.Dataset) -> int:
    shape = ds.shape or ()
    n = 1
    for s in shape:
        n *= int(s)
    return n * int(ds.dtype.itemsize)


def stored_dataset(h: h5py.File | h5py.Group, path: str | Path, name: str, *, field: str | None = None,
                   factor: float = 1.0):
    """The object at ``h[name]`` after checking it is stored inside the file; None if there is no link.

    Refuses soft and external links; for datasets also external storage, virtual datasets, layouts
    other than contiguous/chunked/compact, and declared sizes the file or the memory budget cannot
    back (``factor``: bytes the caller derives per byte read, e.g. 3 for a volume it indexes).
    Groups are returned unchecked beyond their link (the caller says what it expected).
    """
    fld = field or name
    link = h.get(name, getlink=True)
    if link is None:
        return None
    if isinstance(link, h5py.SoftLink):
        raise LSMError(f"is a soft link to {link.path!r}; expected a dataset stored in this file",
                       path=path, field=fld)
    if isinstance(link, h5py.ExternalLink):
        raise LSMError(f"is an external link to {link.filename!r}; expected a dataset stored in this file "
                       f"(links to other files are never followed)", path=path, field=fld)
    if not isinstance(link, h5py.HardLink):
        raise LSMError(f"is a {type(link).__name__}; expected a dataset stored in this file", path=path, field=fld)
    obj = h[name]
    if not isinstance(obj, h5py.Dataset):
        return obj
    if obj.is_virtual:
        raise LSMError("is a virtual dataset (its data lives in other files); expected a dataset stored in "
                       "this file", path=path, field=fld)
    if obj.external:
        raise LSMError(f"has external storage in {str(obj.external[0][0])!r}; expected a dataset stored in "
                       f"this file (external storage is never read)", path=path, field=fld)
    layout = obj.id.get_create_plist().get_layout()
    if layout not in _LAYOUTS:
        raise LSMError(f"has an unsupported storage layout ({layout}); expected contiguous or chunked",
                       path=path, field=fld)
    nbytes = _declared_bytes(obj)
    if _LAYOUTS[layout] == "contiguous" and not obj.compression:
        size = os.stat(path).st_size
        if nbytes > size:
            raise LSMError(f"declares {obj.dtype} {tuple(obj.shape)} ({_gib(nbytes)}) but the file holds only "
                           f"{_gib(size)}; truncated or forged", path=path, field=fld)
    check_budget(nbytes * max(1.0, factor), path=path, field=fld,
                 what=f"{obj.dtype} {tuple(obj.shape)}")
    return obj


def native_dtype(dt: np.dtype) -> np.dtype:
    """``dt`` in the machine's byte order (big-endian data is converted on read, not refused)."""
    return np.dtype(dt).newbyteorder("=")
