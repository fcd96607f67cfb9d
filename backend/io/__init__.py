"""Map I/O: the native format (``native``) and the importers of other formats (``importers``).

The importers (and torch, which the OpenScene one needs) are imported from ``backend.io.importers``
by the code that converts files, never here: describing a map (`lsm info`) loads no model code."""

from __future__ import annotations

from pathlib import Path

from ..errors import LSMError
from .native import SUFFIX, MapHeader, read_header, read_label_counts, read_map, write_map, write_map_chunks

__all__ = ["read_map", "read_header", "read_label_counts", "MapHeader", "write_map", "write_map_chunks", "load_map",
           "find_maps", "SUFFIX"]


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
