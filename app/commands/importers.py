"""`lsm import <format> ...`: convert mapping-system outputs to native .lsm.h5 maps.

One sub-command per registered importer (``backend.io.importers.IMPORTERS``), its arguments made
from the importer's parameter descriptions; every sub-command adds ``-o/--out``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from backend.errors import LSMError
from backend.io.atomic import check_target
from backend.io.importers import IMPORTERS, Importer, Param, get_importer
from backend.io.native import SUFFIX, write_map
from backend.io.probe import probe

from ..progress import progress_bar


def register(sub) -> None:
    """Add ``import`` with one sub-command per registered format."""
    titles = " or ".join(imp.title for imp in IMPORTERS.values())
    p = sub.add_parser("import", help=f"convert a {titles} map to a native {SUFFIX} map",
                       description=f"Convert a {titles} map to a native {SUFFIX} map. "
                                   "The files record neither the cell size nor the encoder: give them if "
                                   "the defaults are wrong.")
    formats = p.add_subparsers(dest="format", metavar="FORMAT")
    formats.required = True
    for imp in IMPORTERS.values():
        f = formats.add_parser(imp.name, help=imp.help, description=imp.description)
        add_arguments(f, imp)
        f.set_defaults(func=run)


def add_arguments(parser: argparse.ArgumentParser, imp: Importer) -> None:
    """The importer's parameters as arguments (dest = the function's keyword), then ``-o/--out``."""
    groups: dict = {}  # group name -> its mutually exclusive argparse group
    for prm in imp.params:
        target = parser
        if prm.group is not None:
            if prm.group not in groups:
                groups[prm.group] = parser.add_mutually_exclusive_group(required=True)
            target = groups[prm.group]
        names, kw = _argument(prm)
        target.add_argument(*names, **kw)
    parser.add_argument("-o", "--out", required=True, metavar=f"OUT{SUFFIX}", help="native map to write")


def _argument(prm: Param) -> tuple[list[str], dict]:
    kw: dict = {"help": prm.help}
    if prm.metavar:
        kw["metavar"] = prm.metavar
    if prm.kind == "paths":
        kw["nargs"] = "+"
    elif prm.kind == "float":
        kw["type"] = float
    elif prm.kind == "choice":
        kw["choices"] = prm.choices
    if prm.positional:
        return [prm.name], kw
    kw.update(dest=prm.name, default=prm.default)
    if prm.required and prm.group is None:
        kw["required"] = True
    return list(prm.flags), kw


def _check_out(out: str) -> Path:
    path = Path(out)
    if not path.name.endswith(SUFFIX):
        raise LSMError(f"expected an output file name ending in {SUFFIX}", path=path, field="-o")
    return check_target(path, field="-o", probe=True)  # a bad output path fails before the import, not after it


def run(args: argparse.Namespace) -> int:
    """Import with the chosen format, write the map atomically and print a one-line summary."""
    imp = get_importer(args.format)
    out = _check_out(args.out)
    for prm in (p for p in imp.params if p.kind in ("path", "paths") and getattr(args, p.name)):
        for f in [getattr(args, prm.name)] if prm.kind == "path" else getattr(args, prm.name):
            probe(f)  # an HDF5 input is opened in a killable child first (a corrupt one could hang)
    with progress_bar(f"importing {imp.title}") as bar:
        m = imp.run({p.name: getattr(args, p.name) for p in imp.params}, progress=bar)
    with progress_bar(f"writing {out.name}") as bar:
        write_map(m, out, progress=bar)
    counts = m.label_counts()
    if counts:
        top = sorted(counts.items(), key=lambda kv: -kv[1])[:5]
        labels = f"labels: {len(counts)} classes (" + ", ".join(f"{k} {v}" for k, v in top) \
            + (", ..." if len(counts) > 5 else "") + ")"
    else:
        labels = "labels: none"
    print(f"wrote {out}: {m.n} voxels, D={m.dim} {m.features.dtype}, {m.cell_size:g} m, "
          f"encoder {m.meta.encoder}, {labels}")
    return 0
