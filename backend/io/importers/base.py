"""What an importer is: its function and its parameters described as data.

The CLI (``lsm import <format>``) builds its sub-commands from these descriptions, so a format
is one module in this package that defines ``IMPORTER`` (plus its line in the registry and its
test); no flag is written a second time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from ...encoders import ENCODER_BY_DIM
from ...latent_map import LatentMap

__all__ = ["Param", "Importer", "encoder_param", "method_param"]

KINDS = ("path", "paths", "float", "str", "choice")


@dataclass(frozen=True)
class Param:
    """One keyword of an import function, as a user gives it.

    - ``name``: the function's keyword (``cell_size``).
    - ``kind``: ``path`` (one file), ``paths`` (one or more files), ``float``, ``str`` or ``choice``
      (one of ``choices``).
    - ``flags``: the command-line spellings (``("--cell-size",)``); empty = a positional argument.
    - ``default``: the function's default (None = the function decides, said in ``help``).
    - ``required``: must be given. ``group``: parameters sharing a group are alternatives, exactly
      one of which must be given (e.g. ``.npy`` or fused ``.pt`` features).
    """

    name: str
    kind: str
    help: str
    flags: tuple[str, ...] = ()
    default: Any = None
    metavar: str | None = None
    choices: tuple[str, ...] = ()
    required: bool = False
    group: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"parameter {self.name!r}: kind {self.kind!r} is not one of {KINDS}")
        if self.kind == "choice" and not self.choices:
            raise ValueError(f"parameter {self.name!r}: a choice needs its choices")

    @property
    def positional(self) -> bool:
        return not self.flags


@dataclass(frozen=True)
class Importer:
    """A registered format: ``function(**values, progress=...) -> LatentMap``.

    ``title`` names the format in messages ("VLMaps"), ``help`` is one line, ``description`` a
    paragraph; ``params`` are the function's keywords in the order the CLI lists them.
    """

    name: str
    title: str
    function: Callable[..., LatentMap]
    help: str
    description: str
    params: tuple[Param, ...]

    def run(self, values: dict[str, Any], *, progress=None) -> LatentMap:
        """Call the import function with the given parameter values (missing ones: their defaults)."""
        kw = {p.name: values.get(p.name, p.default) for p in self.params}
        return self.function(**kw, progress=progress)


def encoder_param() -> Param:
    """``--encoder``: the id recorded in the map; default by feature dimension (encoders.ENCODER_BY_DIM)."""
    table = ", ".join(f"{enc} for {dim}-d" for dim, enc in ENCODER_BY_DIM.items())
    return Param("encoder", "str", f"encoder id to record (default: {table})", flags=("--encoder",), metavar="ID")


def method_param(default: str) -> Param:
    """``--method``: the mapping method recorded in the map."""
    return Param("method", "str", f"mapping method to record (default {default})", flags=("--method",),
                 default=default)
