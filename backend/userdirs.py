"""Per-user folders: the cache root and folders only this user can write.

Below :mod:`backend.io` (the compiled kernels of :mod:`backend.products` use it too, and
``backend.io`` imports them), so it depends on nothing but :mod:`backend.errors`.
"""

from __future__ import annotations

import contextlib
import os
import stat
from pathlib import Path

from .errors import LSMError


def _why(e: OSError) -> str:
    return e.strerror or e.__class__.__name__


def user_cache_dir(*parts: str) -> Path:
    """``$XDG_CACHE_HOME/lsm-inspector/<parts>`` (``~/.cache`` when unset or not absolute, as the
    XDG base-directory rules say); nothing is created."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    root = Path(base) if os.path.isabs(base) else Path.home() / ".cache"
    return root.joinpath("lsm-inspector", *parts)


def _check_private(path: Path, *, field: str | None) -> None:
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        raise LSMError("expected a folder (not a symbolic link or a file)", path=path, field=field)
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        raise LSMError(f"refused: the folder is owned by uid {st.st_uid}, not by this user", path=path, field=field)
    if st.st_mode & 0o022:
        raise LSMError(f"refused: the folder is writable by others (mode {stat.S_IMODE(st.st_mode):o}); "
                       f"expected 0700 or 0755 (chmod go-w)", path=path, field=field)


def private_dir(path: str | Path, *, below: str | Path | None = None, create: bool = False,
                field: str | None = None) -> Path | None:
    """A folder only this user can write: each folder from ``below`` (exclusive; default: the
    parent of ``path``) down to ``path`` must be a real folder (no symbolic link), owned by this
    user and not group- or world-writable, else LSMError. ``create``: missing folders are made 0700;
    without it a missing folder gives None (a read never creates anything)."""
    path = Path(path)
    below = Path(below) if below is not None else path.parent
    chain = [path, *[p for p in path.parents if p != below and below in p.parents]]
    if create:
        try:
            below.mkdir(parents=True, exist_ok=True, mode=0o700)
        except OSError as e:
            raise LSMError(f"cannot make the folder ({_why(e)})", path=below, field=field) from None
    for p in reversed(chain):
        try:
            if create:
                with contextlib.suppress(FileExistsError):
                    os.mkdir(p, 0o700)
            _check_private(p, field=field)
        except FileNotFoundError:
            return None
        except OSError as e:
            raise LSMError(f"cannot make the folder ({_why(e)})", path=p, field=field) from None
    return path
