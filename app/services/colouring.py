"""Colours of a session's shown maps and the legend the page draws: pure functions of the query results.

The palette is ``app.viewer.colours`` (one home for the viewer, the PLY export, the figures and
the page). A requested colouring that cannot be shown falls back and says so: without a query,
the voxels' RGB; confusion colours without a ground truth, match / no match.

``rgb_tint``: the voxels that are not the point of a colouring (non-matches in match colours,
TN in confusion colours) are scaled by their RGB brightness, so the rooms' textures show
through the flat blue / grey (maps without RGB are left as they are).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Callable, Sequence

import numpy as np

from backend.errors import LSMError
from backend.jsonsafe import clean
from backend.latent_map import LatentMap

from app.viewer import colours as pal

SCORE_RANGES = ("query", "fixed")
NEEDS_QUERY = ("match", "score", "confusion")


@dataclass(frozen=True)
class Colouring:
    """What a session asked for: ``colour_by`` (one of ``COLOUR_MODES``) and the heat-map range."""

    colour_by: str = "match"
    score_range: str = "query"  # query: 1st-99th percentile of the shown scores; fixed: fixed_range
    fixed_range: tuple[float, float] = (0.0, 0.6)
    rgb_tint: bool = False  # non-matches / TN scaled by the voxel's RGB brightness

    def with_request(self, colour_by: str, *, score_range: str | None = None,
                     fixed_range: Sequence[float] | None = None) -> "Colouring":
        """A checked copy with the request's values (None keeps the current one)."""
        if colour_by not in pal.COLOUR_MODES:
            raise LSMError(f"unknown colour mode {colour_by!r}; expected one of {', '.join(pal.COLOUR_MODES)}",
                           field="colour_by")
        if score_range is not None and score_range not in SCORE_RANGES:
            raise LSMError(f"score_range must be one of {', '.join(SCORE_RANGES)}", field="score_range")
        fr = self.fixed_range
        if fixed_range is not None:
            lo, hi = (float(v) for v in fixed_range)
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise LSMError("fixed range must be two finite numbers with min < max", field="fixed_range")
            fr = (lo, hi)
        return replace(self, colour_by=colour_by, score_range=score_range or self.score_range, fixed_range=fr)


@dataclass
class SlotInput:
    """One shown map as colouring sees it (a query's mask and truth, or None without a query)."""

    m: LatentMap
    mask: np.ndarray | None = None
    truth: Any = None  # backend.query.Truth
    metrics: dict | None = None
    cosine: Callable[[], np.ndarray] | None = None  # threshold-mode scores, computed on demand


def tint_by_rgb(col: np.ndarray, m: LatentMap, rows: np.ndarray) -> np.ndarray:
    """``col`` with the voxels ``rows`` (bool (N,)) scaled by their RGB brightness (0.45-1.2x)."""
    if m.rgb is None or not rows.any():
        return col
    lum = (np.asarray(m.rgb, np.float32)[rows] @ np.array([0.299, 0.587, 0.114], np.float32)) / 255.0
    out = col.copy()
    out[rows] = np.clip(col[rows] * (0.45 + 0.75 * lum)[:, None], 0, 255).astype(np.uint8)
    return out


def base_colours(m: LatentMap) -> np.ndarray:
    """The colours of a map without a query: its RGB, else its GT labels, else grey."""
    if m.rgb is not None:
        return pal.colour_rgb(m.rgb, m.n)
    return pal.colour_labels(m.labels, m.label_set.colors_rgb(), m.n)


def effective_mode(requested: str, slots: Sequence[SlotInput]) -> str:
    """The colouring that can be shown for ``requested``."""
    has_query = bool(slots) and slots[0].mask is not None
    if requested in NEEDS_QUERY and not has_query:
        return "rgb"
    if requested == "confusion" and slots[0].truth is None:
        return "match"
    return requested


def colour_slots(slots: Sequence[SlotInput], c: Colouring) -> tuple[list[np.ndarray], dict]:
    """(N, 3) uint8 colours of every shown map, and the legend (what is shown, counts, colour bar)."""
    mode = effective_mode(c.colour_by, slots)
    rng = None
    if mode == "score":
        if c.score_range == "fixed":
            rng = c.fixed_range
        else:
            allc = np.concatenate([s.cosine() for s in slots])
            lo, hi = np.percentile(allc, [1, 99])
            rng = (float(lo), float(hi) if hi > lo else float(lo) + 1e-3)
    counts: dict[str, int] = {}
    out = []
    for s in slots:
        m = s.m
        if mode == "match":
            col = pal.colour_match(s.mask)
            if c.rgb_tint:
                col = tint_by_rgb(col, m, ~np.asarray(s.mask, bool))
            n = int(s.mask.sum())
            counts["match"] = counts.get("match", 0) + n
            counts["no match"] = counts.get("no match", 0) + m.n - n
        elif mode == "score":
            col = pal.colour_heat(s.cosine(), *rng)
        elif mode == "gt":
            col = pal.colour_labels(m.labels, m.label_set.colors_rgb(), m.n)
        elif mode == "confusion" and s.truth is not None:
            col = pal.colour_confusion(s.mask, s.truth.truth, s.truth.evaluated)
            if c.rgb_tint:
                col = tint_by_rgb(col, m, np.asarray(s.truth.evaluated, bool) & ~np.asarray(s.mask, bool)
                                  & ~np.asarray(s.truth.truth, bool))
            for key in ("tp", "fp", "fn", "tn"):
                counts[key.upper()] = counts.get(key.upper(), 0) + int((s.metrics or {}).get(key) or 0)
            counts["not evaluated"] = counts.get("not evaluated", 0) + int((~s.truth.evaluated).sum())
        elif mode == "confusion":  # this map has no truth (the main one has): match colours
            col = pal.colour_match(s.mask)
        else:
            col = base_colours(m)
        out.append(col)
    return out, legend(c, mode, rng, counts, slots)


def legend(c: Colouring, mode: str, rng: tuple[float, float] | None, counts: dict,
           slots: Sequence[SlotInput]) -> dict:
    """The legend of colouring ``mode`` (the one shown) for request ``c``."""
    h = pal.hex_of
    items: list[dict] = []
    if mode == "match":
        items = [{"color": h(pal.MATCH), "label": "match", "count": counts.get("match")},
                 {"color": h(pal.NON_MATCH), "label": "no match", "count": counts.get("no match")}]
    elif mode == "confusion":
        items = [{"color": h(pal.TP), "label": "TP", "count": counts.get("TP")},
                 {"color": h(pal.FP), "label": "FP", "count": counts.get("FP")},
                 {"color": h(pal.FN), "label": "FN", "count": counts.get("FN")},
                 {"color": h(pal.TN), "label": "TN", "count": counts.get("TN")},
                 {"color": h(pal.NOT_EVALUATED), "label": "void / unlabeled", "count": counts.get("not evaluated")}]
    elif mode == "gt":
        tally: dict[int, int] = {}
        ls = None
        for s in slots:
            ls = s.m.label_set
            if s.m.labels is not None:
                for i, n in enumerate(np.bincount(s.m.labels.astype(np.int64), minlength=len(ls))):
                    if n:
                        tally[i] = tally.get(i, 0) + int(n)
        if ls is not None:
            items = [{"color": ls.colors[i], "label": ls.names[i], "count": n}
                     for i, n in sorted(tally.items(), key=lambda kv: -kv[1])]
    elif mode == "rgb":
        items = [{"color": None, "label": "voxel RGB colour", "count": None}]
    out: dict[str, Any] = {"colour_by": mode, "requested": c.colour_by, "items": items}
    if mode == "score":
        lut = pal.heat_lut()
        out["colorbar"] = {"min": rng[0], "max": rng[1], "range": c.score_range,
                           "label": "cosine similarity to the query",
                           "stops": [h(lut[k]) for k in range(0, 256, 32)] + [h(lut[255])]}
    if c.colour_by != mode:
        out["note"] = {"match": "confusion colours need a ground truth; showing match / no match",
                       "rgb": "run a query first; showing voxel colours"}.get(mode)
    return clean(out)
