"""`lsm figure`: figures for papers.

The first positional picks the figure family, so more can join without new commands:

- ``lsm figure queries MAPS... --queries TEXT...``: the query grid (the paper's Figure 1), rows =
  maps, columns = queries, matches orange on blue shaded voxels (app/render/).

Each family is one entry of :data:`FAMILIES` (help, ``add_arguments(parser)``, ``run(args)``) and
:func:`family_of` maps the first positional to one (the eval figures will take an existing
``lsm eval`` folder there).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.commands.params import add_query_arguments, params_from_args
from app.commands.query import add_encoder_arguments
from backend.errors import LSMError

MAX_MAPS = 12
MAX_QUERIES = 12


def _dpi(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number; expected dots per inch, e.g. 300") from None
    if not (50 <= v <= 1200):
        raise argparse.ArgumentTypeError(f"{text!r}: expected 50 to 1200 dots per inch")
    return v


def _queries_arguments(p: argparse.ArgumentParser) -> None:
    from app.render.voxels import VIEWS

    p.add_argument("maps", nargs="+", metavar="MAP", help="maps (.lsm.h5), one row each")
    p.add_argument("--queries", nargs="+", required=True, metavar="TEXT",
                   help="queries, one column each, e.g. sofa couch 'white sofa' striped relax")
    add_query_arguments(p)
    add_encoder_arguments(p)
    p.add_argument("--view", default="top", metavar="|".join(VIEWS) + "|CAMERA.json",
                   help="camera: top (straight down, north up), oblique (from the south-west), or a JSON file "
                        '{"azimuth": deg, "elevation": deg} (default top)')
    p.add_argument("--height-cut", default="auto", metavar="M|auto|none",
                   help="hide voxels above this height in metres (map z); auto: the ceiling, from the GT labels "
                        "(default auto)")
    p.add_argument("--rgb-tint", action="store_true", help="scale the blue of non-matches by the voxel's RGB brightness")


def _run_queries(args) -> int:
    from app.render import figure_queries

    out = Path(args.out) if args.out else Path("figure_queries.pdf")
    if len(args.maps) > MAX_MAPS:
        raise LSMError(f"{len(args.maps)} maps; at most {MAX_MAPS} rows", field="MAPS")
    if len(args.queries) > MAX_QUERIES:
        raise LSMError(f"{len(args.queries)} queries; at most {MAX_QUERIES} columns", field="--queries")
    height_cut = args.height_cut if args.height_cut in ("auto", "none") else _metres(args.height_cut)
    params = [params_from_args(args, text=q) for q in args.queries]  # checks the mode's options first
    written = figure_queries(args.maps, params, out=out, encoder=args.encoder, force_encoder=args.force_encoder,
                             view=args.view, height_cut=height_cut, rgb_tint=args.rgb_tint, dpi=args.dpi,
                             width=args.width)
    print(f"{written}: {len(args.maps)} maps x {len(args.queries)} queries")
    return 0


def _metres(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise LSMError(f"expected metres, auto or none, got {text!r}", field="--height-cut") from None
    if v != v or abs(v) > 1e9:
        raise LSMError(f"expected a finite height in metres, got {text!r}", field="--height-cut")
    return v


# family name -> (help, add its arguments, run)
FAMILIES = {
    "queries": ("the query grid (Figure 1): rows = maps, columns = queries", _queries_arguments, _run_queries),
}


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default=None, help="output .pdf, .svg (vector text) or .png (default figure_queries.pdf)")
    p.add_argument("--dpi", type=_dpi, default=300.0, help="dots per inch of the PNG and of the 3D panels (default 300)")
    p.add_argument("--width", default="column", metavar="column|page|INCHES",
                   help="figure width: column 3.5 in, page 7.16 in, or inches (default column); text is 8 pt")


def register(sub) -> None:
    p = sub.add_parser("figure", help="figures for papers (query grid)",
                       description="Figures for papers, rendered headless and deterministic. "
                                   + " ".join(f"`lsm figure {k} ...`: {v[0]}." for k, v in FAMILIES.items())
                                   + " See docs/figures.md.")
    p.add_argument("what", metavar="|".join(FAMILIES) + "|EVAL_DIR", help="which figure: " + "; ".join(
        f"{k}: {v[0]}" for k, v in FAMILIES.items()) + "; or an `lsm eval` output folder: every figure of the paper "
        "and Table I from its tables (lsm figure EVAL_DIR --help)")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="the figure's arguments (lsm figure FAMILY --help)")
    p.set_defaults(func=run)


class _Parser(argparse.ArgumentParser):
    """A family's parser: a bad flag or value is one LSMError line (exit 2), like every other error."""

    def error(self, message: str):
        raise LSMError(message, field=self.prog)


def family_parser(name: str) -> argparse.ArgumentParser:
    """The argument parser of figure family ``name``."""
    help_, add, _ = FAMILIES[name]
    p = _Parser(prog=f"lsm figure {name}", description=help_)
    add(p)
    _common(p)
    return p


def family_of(what: str) -> str:
    """The figure family the first positional names."""
    if what in FAMILIES:
        return what
    raise LSMError(f"unknown figure {what!r}; expected one of {', '.join(FAMILIES)} or an `lsm eval` output folder",
                   field="FIGURE")


def run(args) -> int:
    if args.what not in FAMILIES and Path(args.what).is_dir():  # lsm figure EVAL_DIR [options]
        from app.figure_eval import run_cli

        return run_cli(args.what, args.rest)
    name = family_of(args.what)
    p = family_parser(name)
    try:
        sub = p.parse_args(args.rest)
    except SystemExit as e:  # --help
        return int(e.code or 0)
    return FAMILIES[name][2](sub)
