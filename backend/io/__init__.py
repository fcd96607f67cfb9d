"""Map I/O: the native format and importers for VLMaps and OpenScene outputs."""

from __future__ import annotations

from pathlib import Path

from ..errors import LSMError
from .native import SUFFIX, MapHeader, read_header, read_map, write_map
from .openscene import import_openscene  # noqa: F401
from .torchsafe import safe_torch_load  # noqa: F401
from .vlmaps import import_vlmaps  # noqa: F401

__all__ = ["read_map", "read_header", "MapHeader", "write_map", "load_map", "find_maps", "SUFFIX"]


def load_map(path: str | Path, *, mmap: bool = False):
    """Load a native ``.lsm.h5`` map (importers convert other formats to it)."""
    return read_map(path, mmap=mmap)


def find_maps(paths) -> list[Path]:
    """Expand files and directories into a sorted list of ``.lsm.h5`` files."""
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            out.extend(sorted(p.glob(f"*{SUFFIX}")))
        elif p.is_file():
            out.append(p)
        else:
            raise LSMError("no such file or directory", path=p)
    if not out:
        raise LSMError(f"no {SUFFIX} maps found in {', '.join(map(str, paths))}")
    return out
