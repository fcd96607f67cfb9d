"""The one check every reader makes before it opens a file: it names a regular file.

Below ``backend.io`` (numpy-free, no h5py) so that modules ``backend.io`` itself imports, such as
``backend.encoders`` (embedding tables), can use it without an import circle.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from .errors import LSMError

__all__ = ["regular_file"]


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device")):
        if test(mode):
            return name
    return "a special file"


def regular_file(path: str | Path, *, field: str | None = None, missing: str = "no such file",
                 expected: str = "a regular file") -> Path:
    """``path`` as a Path if it names a regular file (symlinks to one are followed); else LSMError.

    Checked with ``os.stat`` before anything opens the file, so a FIFO or device is never opened
    (opening a FIFO blocks). ``missing``: the message for a path that does not exist;
    ``expected``: what the caller wanted, for the message about anything else.
    """
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise LSMError(missing, path=path, field=field) from None
    except OSError as e:
        raise LSMError(f"cannot be read ({e.strerror or e})", path=path, field=field) from None
    if not stat.S_ISREG(st.st_mode):
        raise LSMError(f"is {_kind(st.st_mode)}, not a regular file; expected {expected}", path=path, field=field)
    return path
