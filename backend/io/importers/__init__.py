"""Importers of mapping-system outputs: one module per format, registered here.

Each module defines its import function and ``IMPORTER`` (:class:`base.Importer`: the function,
a description and its parameters as data); ``lsm import <format>`` is generated from
:data:`IMPORTERS`. A new format is one module plus its line below and its test.
"""

from __future__ import annotations

from ...errors import LSMError
from . import openscene, vlmaps
from .base import Importer, Param
from .openscene import import_openscene
from .vlmaps import import_vlmaps

__all__ = ["IMPORTERS", "Importer", "Param", "get_importer", "import_openscene", "import_vlmaps"]

IMPORTERS: dict[str, Importer] = {imp.name: imp for imp in (vlmaps.IMPORTER, openscene.IMPORTER)}


def get_importer(name: str) -> Importer:
    """The registered importer of format ``name``."""
    if name not in IMPORTERS:
        raise LSMError(f"unknown map format {name!r}; expected one of {', '.join(IMPORTERS)}", field="format")
    return IMPORTERS[name]
