"""`lsm query MAP TEXT`: run one text query on a map, optionally score it against ground truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from backend.encoders import resolve_encoder
from backend.errors import LSMError
from backend.io import load_map
from backend.io.export import export_points
from backend.query import MODES, PostProcess, default_truth, run_query, truth_mask

MATCH = (255, 127, 14)  # #ff7f0e
NON_MATCH = (31, 119, 180)  # #1f77b4


def add_query_options(p) -> None:
    """Options shared by `lsm query` and the dashboard's CLI."""
    p.add_argument("--mode", choices=MODES, default="vlmaps", help="query mode (methods.md §2); default vlmaps")
    p.add_argument("--threshold", type=float, default=0.25, help="threshold mode: cosine cut-off tau (default 0.25)")
    p.add_argument("--templates", choices=["none", "openscene", "vlmaps"], default="none",
                   help="prompt template set averaged into the text embedding")
    p.add_argument("--negatives", choices=["other", "labels"], default="other",
                   help="vlmaps mode: compare against 'other' or every label name plus 'other'")
    p.add_argument("--postprocess", choices=["3d", "topdown", "none"], default="3d",
                   help="vlmaps mode: post-processing on the 3D grid, top-down in 2D (reference code), or none")
    for step in ("closing", "blur", "thr", "dilation"):
        p.add_argument(f"--no-{step}", action="store_true", help=f"vlmaps mode: skip the {step} step")
    p.add_argument("--relevancy-negatives", default="object,things,stuff,texture",
                   help="relevancy mode: comma-separated canonical negatives")
    p.add_argument("--temperature", type=float, default=0.1, help="relevancy mode: softmax temperature")
    p.add_argument("--cutoff", type=float, default=0.5, help="relevancy mode: mask = relevancy >= cutoff")
    p.add_argument("--encoder", default=None, help="text encoder id (default: the map's recorded encoder)")
    p.add_argument("--force-encoder", action="store_true",
                   help="accept an encoder whose id differs from the map's (same dimension required)")


def query_kwargs(args) -> dict:
    pp = PostProcess(where=args.postprocess, closing=not args.no_closing, blur=not args.no_blur,
                     threshold=not args.no_thr, dilation=not args.no_dilation)
    negs = [s.strip() for s in args.relevancy_negatives.split(",") if s.strip()]
    return dict(mode=args.mode, templates=args.templates, threshold=args.threshold, negatives=args.negatives,
                postprocess_opts=pp, relevancy_negatives=negs, temperature=args.temperature, cutoff=args.cutoff,
                force_encoder=args.force_encoder)


def register(sub) -> None:
    p = sub.add_parser("query", help="run a text query on a map",
                       description="Run a text query on a map; with ground truth, print TP/FP/FN, precision, "
                                   "recall, F1 and IoU (methods.md §3.2).")
    p.add_argument("map", help="a .lsm.h5 map")
    p.add_argument("text", help="the query, e.g. 'sofa' or 'place to sit'")
    add_query_options(p)
    p.add_argument("--gt", default=None,
                   help="ground-truth labels, comma-separated (default: the query itself when it is a label name)")
    p.add_argument("--include-void", action="store_true", help="count void/unlabeled voxels as negatives")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", default=None, help="write the mask (.npy, bool) or coloured voxel centres (.ply)")
    p.set_defaults(func=run)


def _clean(x):
    return None if isinstance(x, float) and math.isnan(x) else x


def run(args) -> int:
    m = load_map(args.map)
    enc = resolve_encoder(m, args.encoder, force=args.force_encoder)
    res = run_query(m, args.text, enc, **query_kwargs(args))
    gt = [s.strip() for s in args.gt.split(",") if s.strip()] if args.gt else None
    if gt is None and m.labels is not None:
        gt = default_truth(m, res.text)
    metrics = None
    if gt:
        from backend.metrics.queryability import confusion_metrics

        truth, evaluated = truth_mask(m, gt, include_void=args.include_void)
        metrics = {k: _clean(v) for k, v in confusion_metrics(res.mask, truth, evaluated).items()}
    if args.out:
        out = Path(args.out)
        if out.suffix == ".npy":
            from backend.io.atomic import atomic_path

            with atomic_path(out, suffix=".npy") as tmp:
                np.save(tmp, res.mask)
        elif out.suffix == ".ply":
            colors = np.where(res.mask[:, None], np.array(MATCH, np.uint8), np.array(NON_MATCH, np.uint8))
            export_points(out, m.positions, colors)
        else:
            raise LSMError("expected a .npy or .ply output file", path=out, field="--out")
    doc = {"map": args.map, "query": res.text, "mode": res.mode, "n_voxels": m.n, "n_matches": res.n_matches,
           "metrics": metrics}
    if args.json:
        print(json.dumps(doc))
        return 0
    print(f"{args.map}: {res.text!r} ({res.mode}) matches {res.n_matches:,} of {m.n:,} voxels")
    if metrics:
        f = lambda v: "n/a" if v is None else f"{v:.3f}"
        print(f"  gt {', '.join(gt) if isinstance(gt[0], str) else ', '.join(m.label_set.names[i] for i in gt)}: "
              f"TP {metrics['tp']:,}  FP {metrics['fp']:,}  FN {metrics['fn']:,}  "
              f"P {f(metrics['precision'])}  R {f(metrics['recall'])}  F1 {f(metrics['f1'])}  "
              f"IoU {f(metrics['iou'])}")
    return 0
