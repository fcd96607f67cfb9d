"""`lsm query MAP TEXT`: run one text query on a map, optionally score it against ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from app.commands.params import add_query_arguments, add_truth_arguments, params_from_args, truth_from_args
from backend.encoders import resolve_encoder
from backend.errors import LSMError
from backend.io import load_map
from backend.io.probe import probe
from backend.io.atomic import atomic_path, check_target
from backend.io.export import export_points
from backend.jsonsafe import clean
from backend import query
from backend.query import fastpath


def add_encoder_arguments(p) -> None:
    """``--encoder`` / ``--force-encoder`` of `lsm query`."""
    p.add_argument("--encoder", default=None, help="text encoder id (default: the map's recorded encoder)")
    p.add_argument("--force-encoder", action="store_true",
                   help="accept an encoder whose id differs from the map's (same dimension required)")


def register(sub) -> None:
    p = sub.add_parser("query", help="run a text query on a map",
                       description="Run a text query on a map; with ground truth, print TP/FP/FN, precision, "
                                   "recall, F1 and IoU (methods.md §3.2).")
    p.add_argument("map", help="a .lsm.h5 map")
    p.add_argument("text", help="the query, e.g. 'sofa' or 'place to sit'")
    add_query_arguments(p)
    add_encoder_arguments(p)
    add_truth_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", default=None, help="write the mask (.npy, bool) or coloured voxel centres (.ply)")
    p.set_defaults(func=run)


def run(args) -> int:
    params = params_from_args(args)
    tp = truth_from_args(args)
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix not in (".npy", ".ply"):
        raise LSMError("expected a .npy or .ply output file", path=out, field="--out")
    if out is not None:
        check_target(out, field="--out", probe=True)  # a bad output path fails before the work, not after it
    m = load_map(probe(args.map), mmap=True)  # features mapped from the file: no copy, pages shared with the cache
    enc = resolve_encoder(m, args.encoder, force=args.force_encoder)
    m.norms  # one pass over every feature (and its check), which drops the pages it read as it goes
    # (backend/pages.py): the query's passes and memory come on top of a block of the map, not of the map
    with fastpath.without_build():  # one shot: a cached basis is used, none is started and abandoned at exit
        res = query.run(m, params, enc, force_encoder=args.force_encoder)
    if tp.mode == "labels" and m.labels is None:
        raise LSMError("the map has no ground-truth labels", path=args.map, field="--gt")
    truth = query.resolve_truth(m, res.text, tp)
    metrics = None
    if truth is not None:
        from backend.metrics.queryability import confusion_metrics

        metrics = clean(confusion_metrics(res.mask, truth.truth, truth.evaluated))
    if out is not None and out.suffix == ".npy":
        with atomic_path(out, suffix=".npy", field="--out") as tmp:
            np.save(tmp, res.mask)
    elif out is not None:
        from app.viewer.colours import MATCH, NON_MATCH

        colors = np.where(res.mask[:, None], np.array(MATCH, np.uint8), np.array(NON_MATCH, np.uint8))
        export_points(out, m.positions, colors)
    doc = {"map": args.map, "query": res.text, "mode": res.mode, "n_voxels": m.n, "n_matches": res.n_matches,
           "metrics": metrics}
    if args.json:
        print(json.dumps(doc))
        return 0
    print(f"{args.map}: {res.text!r} ({res.mode}) matches {res.n_matches:,} of {m.n:,} voxels")
    if metrics:
        f = lambda v: "n/a" if v is None else f"{v:.3f}"
        print(f"  gt {', '.join(m.label_set.names[i] for i in truth.label_ids)}: "
              f"TP {metrics['tp']:,}  FP {metrics['fp']:,}  FN {metrics['fn']:,}  "
              f"P {f(metrics['precision'])}  R {f(metrics['recall'])}  F1 {f(metrics['f1'])}  "
              f"IoU {f(metrics['iou'])}")
    return 0
