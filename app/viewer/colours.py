"""One palette for the viewer, the PLY exports, the figures and the page:
matches orange (#ff7f0e), non-matches blue (#1f77b4); GT labels in the mpcat40 colours;
TP green, FP red, FN purple, TN light grey; scores in viridis.
"""

from __future__ import annotations

from typing import Literal, Sequence

import numpy as np

# ---------------------------------------------------------------------------------------------
# matches orange, non-matches blue, TP green / FP red / FN purple / TN grey (the paper's qualitative figure)
MATCH = (255, 127, 14)  # #ff7f0e
NON_MATCH = (31, 119, 180)  # #1f77b4
TP = (44, 160, 44)  # #2ca02c
FP = (214, 39, 40)  # #d62728
FN = (148, 103, 189)  # #9467bd
TN = (211, 211, 211)  # #d3d3d3 light grey
NOT_EVALUATED = (120, 120, 120)  # void / unlabeled voxels: excluded from evaluation
HIGHLIGHT = (255, 215, 0)  # picked instance
SELECTION = (0, 229, 255)  # box selection
NO_RGB = (160, 160, 160)

ColourBy = Literal["match", "score", "gt", "rgb", "confusion"]
COLOUR_MODES: tuple[str, ...] = ("match", "score", "gt", "rgb", "confusion")


def hex_of(rgb: Sequence[int]) -> str:
    return "#%02x%02x%02x" % tuple(int(c) for c in rgb)


def palette() -> dict[str, str]:
    """The named colours as hex, for the page (``GET /api/schema``) and anything else that draws."""
    names = {"match": MATCH, "non_match": NON_MATCH, "tp": TP, "fp": FP, "fn": FN, "tn": TN,
             "not_evaluated": NOT_EVALUATED, "highlight": HIGHLIGHT, "selection": SELECTION, "no_rgb": NO_RGB}
    return {k: hex_of(v) for k, v in names.items()}


def _viridis_lut() -> np.ndarray:
    """(256, 3) uint8 viridis, interpolated from plotly's 10 stops."""
    from plotly.colors import sequential

    stops = np.array([[int(h[1:3], 16), int(h[3:5], 16), int(h[5:7], 16)] for h in sequential.Viridis], float)
    x = np.linspace(0, 1, len(stops))
    t = np.linspace(0, 1, 256)
    return np.stack([np.interp(t, x, stops[:, k]) for k in range(3)], axis=1).round().astype(np.uint8)


_LUT: np.ndarray | None = None


def heat_lut() -> np.ndarray:
    global _LUT
    if _LUT is None:
        _LUT = _viridis_lut()
    return _LUT


def colour_match(mask: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: matches orange, non-matches blue."""
    out = np.empty((len(mask), 3), np.uint8)
    out[:] = NON_MATCH
    out[np.asarray(mask, bool)] = MATCH
    return out


def colour_heat(scores: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(N, 3) uint8 viridis heat map of ``scores`` clipped to [lo, hi]."""
    lut = heat_lut()
    span = max(float(hi) - float(lo), 1e-12)
    k = np.clip((np.asarray(scores, np.float32) - lo) * (255.0 / span), 0, 255).astype(np.uint8)
    return lut[k]


def colour_labels(labels: np.ndarray | None, palette: np.ndarray, n: int) -> np.ndarray:
    """(N, 3) uint8 ground-truth label colours (grey without labels)."""
    if labels is None:
        out = np.empty((n, 3), np.uint8)
        out[:] = NO_RGB
        return out
    return palette[np.asarray(labels, np.int64)]


def colour_rgb(rgb: np.ndarray | None, n: int) -> np.ndarray:
    if rgb is None:
        out = np.empty((n, 3), np.uint8)
        out[:] = NO_RGB
        return out
    return np.ascontiguousarray(rgb, dtype=np.uint8)


def colour_confusion(mask: np.ndarray, truth: np.ndarray, evaluated: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: TP green, FP red, FN purple, TN light grey, not evaluated dark grey."""
    mask = np.asarray(mask, bool)
    truth = np.asarray(truth, bool)
    evaluated = np.asarray(evaluated, bool)
    out = np.empty((len(mask), 3), np.uint8)
    out[:] = NOT_EVALUATED
    out[evaluated & ~mask & ~truth] = TN
    out[evaluated & mask & truth] = TP
    out[evaluated & mask & ~truth] = FP
    out[evaluated & ~mask & truth] = FN
    return out


