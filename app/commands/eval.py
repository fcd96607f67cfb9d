"""`lsm eval MAPS_OR_DIRS... --out DIR`: the full evaluation of methods.md §3-6 with its report."""

from __future__ import annotations

import time
from pathlib import Path

import argparse

from app.progress import progress_bar
from backend.errors import LSMError
from backend.evaluation import PRESETS, QUERY_SETS, EvalOptions
from backend.evaluation.options import CONVENTIONS
from backend.io.atomic import check_target
from backend.query import mode_names, option


def _modes(text: str) -> tuple[str, ...]:
    modes = tuple(dict.fromkeys(m.strip() for m in text.split(",") if m.strip()))
    known = mode_names()
    bad = [m for m in modes if m not in known]
    if bad or not modes:
        raise argparse.ArgumentTypeError(f"expected a comma-separated subset of {', '.join(known)}, got {text!r}")
    return modes


def _resolutions(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated cell sizes in metres, e.g. 0.05,0.1,0.2, "
                                         f"got {text!r}") from None
    if not vals or any(not (v > 0) for v in vals):
        raise argparse.ArgumentTypeError(f"expected positive cell sizes in metres, got {text!r}")
    return vals


def _subsample(text: str):
    if text.strip().lower() in ("none", "all", "1", "1.0"):
        return None
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a ratio in (0, 1] or 'none', got {text!r}") from None
    if not (0 < v <= 1):
        raise argparse.ArgumentTypeError(f"expected a ratio in (0, 1] or 'none', got {text!r}")
    return v


EXPLICIT = ("queries", "templates", "subsample")  # conventions that have their own flag above


def register(sub) -> None:
    p = sub.add_parser(
        "eval", help="evaluate maps: queryability, distinctness, resolution; tables and an HTML report",
        description="Evaluate maps with ground truth as in Pekkanen et al. (IROS 2025): queryability of every "
                    "query in each mode (Table I), intra- and inter-map distinctness (dispersion ratios, Gaussian "
                    "W2, Kruskal-Wallis per label) and the resolution sweep. Writes queryability.csv, "
                    "queryability_summary.csv, intra.csv, inter_pairs.csv.gz, inter_summary.csv, resolution.csv, "
                    "summary.json, report.html and figures/*.png|svg into --out. See docs/methods.md.")
    p.add_argument("maps", nargs="+", metavar="MAPS_OR_DIRS", help=".lsm.h5 maps or folders of them")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--modes", type=_modes, default=None, metavar="A,B",
                   help=f"comma-separated query modes, some of {','.join(mode_names())} "
                        f"(default: {','.join(EvalOptions().modes)})")
    p.add_argument("--queries", default=None,
                   help="'mpcat40' (default: the 40 labels), 'mpcat40+void' (42, as the reference preset) or a "
                        "file with one query per line, 'text' or 'text: label, label'")
    p.add_argument("--templates", choices=option("templates").choices, default=None,
                   help="prompt template set (default: none; the reference preset uses vlmaps for vlmaps mode)")
    p.add_argument("--subsample", type=_subsample, default=False,
                   help="per-label subsample ratio for distinctness, or 'none' (default 0.1; reference: none)")
    p.add_argument("--seed", type=int, default=None, help="seed of the subsampling (default 0)")
    p.add_argument("--resolutions", type=_resolutions, default=None,
                   help="cell sizes of the resolution sweep in metres (default 0.05,0.1,0.2)")
    p.add_argument("--preset", choices=PRESETS, default="paper",
                   help="paper (default) or reference: the authors' released code (methods.md §8)")
    conv = p.add_argument_group(
        "conventions", "each option on which the presets differ (docs/methods.md §8), to set one alone; "
                       "default: the preset's value")
    for c in CONVENTIONS:
        if c.name in EXPLICIT:
            continue
        flag = "--" + c.name.replace("_", "-")
        if isinstance(c.paper, bool):
            conv.add_argument(flag, dest=c.name, action=argparse.BooleanOptionalAction, default=None,
                              help=f"{c.title} (paper: {c.paper}, reference: {c.reference})")
        else:
            conv.add_argument(flag, dest=c.name, default=None, metavar="VALUE",
                              help=f"{c.title} (paper: {c.paper}, reference: {c.reference})")
    p.add_argument("--encoder", default=None, help="text encoder id (default: each map's recorded encoder)")
    p.add_argument("--force-encoder", action="store_true",
                   help="accept an encoder whose id differs from the maps' (same dimension required)")
    p.add_argument("--jobs", type=int, default=1, help="threads over maps and W2 pairs (default 1; local executor)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local (default): threads of this process; ray: Ray tasks where the maps are, on this "
                        "machine or a cluster (the optional 'ray' extra; docs/cluster.md). Same results")
    p.add_argument("--address", default=None, metavar="auto|ray://HOST:PORT|HOST:PORT",
                   help="with --executor ray: the Ray cluster to join ('auto': the one started on this node with "
                        "'ray start'); default: start a Ray on this machine for the run")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG/SVG figures (report.html is still written)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from backend.evaluation import evaluate, load_queries, staged_output, summary_dict, write_results
    from backend.io import find_maps, read_map
    from backend.io.probe import probe
    from backend.labels import mpcat40

    from app.report import find_browser, write_report

    t0 = time.perf_counter()
    if args.jobs < 1:
        raise LSMError(f"--jobs must be >= 1, got {args.jobs}", field="--jobs")
    if args.address is not None and args.executor != "ray":
        raise LSMError("--address needs --executor ray", field="--address")
    out = check_target(args.out, field="--out", directory=True, probe=True)  # before the work, not after it
    paths = find_maps(args.maps)
    maps = [read_map(probe(p), mmap=True) for p in paths]
    queries = args.queries
    if queries is not None and queries not in QUERY_SETS:
        queries = load_queries(args.queries, maps[0].label_set if maps else mpcat40())
    if not args.no_figures and find_browser() is None:
        raise LSMError("no Chromium found to render the PNG/SVG figures; install chromium, set BROWSER_PATH, "
                       "or pass --no-figures", field="--out")
    with progress_bar("eval", enabled=False if args.quiet else None) as progress:
        sub = lambda f, msg: progress(0.9 * f, msg)
        res = evaluate(maps, preset=args.preset, modes=args.modes, queries=queries, templates=args.templates,
                       subsample="default" if args.subsample is False else args.subsample, seed=args.seed,
                       resolutions=args.resolutions, encoder=args.encoder,
                       force_encoder=args.force_encoder, jobs=args.jobs, progress=sub,
                       executor=args.executor, address=args.address,
                       **{c.name: getattr(args, c.name) for c in CONVENTIONS if c.name not in EXPLICIT})
        with staged_output(out) as tmp:  # every file in a temporary folder, moved in at the end
            write_results(res, tmp)
            progress(0.92, "report")
            write_report(summary_dict(res), tmp, simulated=res.simulated, images=not args.no_figures,
                         progress=lambda f, msg: progress(0.92 + 0.08 * f, msg))
        progress(1.0, "done")
    if not args.quiet:
        _print_summary(res, out, time.perf_counter() - t0)
    return 0


def _print_summary(res, out: Path, seconds: float) -> None:
    def f(v):
        return "n/a" if v is None or v != v else f"{v:.3f}"

    note = "  (SIMULATED maps)" if res.simulated else ""
    print(f"{len(res.maps)} maps evaluated in {seconds:.0f} s{note}; results in {out}/")
    print(f"{'method':18s} {'encoder':14s} {'mode':13s} {'F1':>6s} {'P':>6s} {'R':>6s} {'IoU':>6s} {'rows':>5s}")
    for r in res.queryability_summary:
        print(f"{r['method']:18s} {r['encoder']:14s} {r['mode']:13s} {f(r['f1']):>6s} {f(r['precision']):>6s} "
              f"{f(r['recall']):>6s} {f(r['iou']):>6s} {r['n_rows']:>5d}")
    for r in res.inter_summary:
        if r["kind"] == "method":
            print(f"{r['method']:18s} W2 median matching {f(r['median_matching'])}, non-matching "
                  f"{f(r['median_non_matching'])}, ratio {f(r['ratio'])}; intra ratios > 1: "
                  f"{r['n_above_one']} of {r['n_labels']}")
    for s in res.skipped[:5]:
        print(f"note: {s}")
    if len(res.skipped) > 5:
        print(f"note: ... {len(res.skipped) - 5} more in summary.json ('skipped')")
