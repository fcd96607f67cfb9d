"""Map I/O: the native format (``native``) and the importers of other formats (``importers``)."""

from __future__ import annotations

from pathlib import Path

from ..errors import LSMError
from .importers import IMPORTERS, get_importer, import_openscene, import_vlmaps
from .native import SUFFIX, MapHeader, read_header, read_label_counts, read_map, write_map
from .torchsafe import safe_torch_load

__all__ = ["read_map", "read_header", "read_label_counts", "MapHeader", "write_map", "load_map", "find_maps", "SUFFIX",
           "IMPORTERS", "get_importer", "import_openscene", "import_vlmaps", "safe_torch_load"]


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
