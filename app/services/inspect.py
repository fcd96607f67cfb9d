"""Inspecting a session's shown maps: one voxel's details, the voxel a click ray hits, a box selection.

Functions of the shown clouds (``app.viewer.MapCloud``: map, world offset, rows left by the
height cut) and of the session's query results; no state of their own.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from backend.errors import LSMError
from backend.jsonsafe import clean
from backend.latent_map import LatentMap

from app.viewer import CameraPose, MapCloud, hex_of, ray_pick, rect_select

from .panels import confusion


def voxel_info(m: LatentMap, row: int, *, map_id: str, slot=None, label_embeddings: np.ndarray | None = None) -> dict:
    """Label, instance, RGB of voxel ``row``; with a query (``slot``: its result on this map) the
    voxel's similarity, score and match; with ``label_embeddings`` the five nearest label names."""
    if not isinstance(row, int) or not 0 <= row < m.n:
        raise LSMError(f"voxel row {row} out of range 0..{m.n - 1}", field="row", status=404)
    ls = m.label_set
    feat = np.asarray(m.features[row], np.float32)
    nrm = float(m.norms[row])
    d: dict[str, Any] = {"map_id": map_id, "row": row, "index": m.indices[row].tolist(),
                         "position": [float(v) for v in m.positions[row]], "feature_norm": nrm}
    if m.labels is not None:
        lab = int(m.labels[row])
        d.update(label=ls.names[lab], label_id=lab, label_color=ls.colors[lab])
    d["instance"] = int(m.instances[row]) if m.instances is not None else None
    d["rgb"] = hex_of(m.rgb[row]) if m.rgb is not None else None
    if label_embeddings is not None:
        sims = (label_embeddings @ feat) / nrm if nrm > 0 else np.zeros(len(label_embeddings), np.float32)
        ids = ls.query_ids
        d["nearest_labels"] = [{"label": ls.names[ids[k]], "similarity": float(sims[k])}
                               for k in np.argsort(-sims)[:5]]
    if slot is not None and slot.result is not None:
        res = slot.result
        d["similarity"] = float(feat @ slot.tq / nrm) if nrm > 0 else 0.0
        d["score"] = float(res.scores[row])
        d["score_name"] = res.score_name
        d["match"] = bool(res.mask[row])
        d["query"] = res.text
        if slot.truth is not None:
            d["gt_positive"] = bool(slot.truth.truth[row])
    return clean(d)


def instance_rows(m: LatentMap, row: int) -> np.ndarray:
    """The rows of the instance voxel ``row`` belongs to (just ``row`` without instances)."""
    if m.instances is not None and int(m.instances[row]) >= 0:
        return np.flatnonzero(m.instances == m.instances[row])
    return np.array([row])


def pick(clouds: Sequence[MapCloud], origin: Sequence[float], direction: Sequence[float]) -> tuple[int, int] | None:
    """(slot, row) of the first shown voxel the ray hits across the clouds, or None."""
    best = None
    o = np.asarray(origin, np.float64)
    d = np.asarray(direction, np.float64)
    for cloud in clouds:
        pos = cloud.shown_positions()
        k = ray_pick(pos, o, d, cell_size=cloud.latent_map.cell_size)
        if k is None:
            continue
        t = float(np.dot(pos[k] - o, d))
        if best is None or t < best[0]:
            best = (t, cloud.slot, int(cloud.rows[k]))
    return None if best is None else best[1:]


def selection_summary(m: LatentMap, sel: np.ndarray, slot: Any, d: dict[str, Any]) -> dict[str, Any]:
    """Fill ``d`` with what the boolean ``sel`` picks out of ``m``: the count, the matches and
    metrics inside under the slot's current query, and the label histogram (15 largest). The one
    summary of a box selection and a projector selection."""
    n = int(sel.sum())
    d["n_selected"] = n
    if slot is not None and slot.result is not None:
        d["n_matches"] = int((slot.result.mask & sel).sum())
        if slot.truth is not None:
            d["metrics"] = confusion(slot.result.mask[sel], slot.truth.truth[sel], slot.truth.evaluated[sel])
    if m.labels is not None and n:
        ls = m.label_set
        cnt = np.bincount(m.labels[sel].astype(np.int64), minlength=len(ls))
        d["labels"] = [{"label": ls.names[i], "color": ls.colors[i], "count": int(cnt[i])}
                       for i in np.argsort(-cnt) if cnt[i] > 0][:15]
    return d


def select(clouds: Sequence[MapCloud], slots: Sequence[Any], map_ids: Sequence[str], camera: CameraPose,
           screen_min: Sequence[float], screen_max: Sequence[float]) -> tuple[dict, list]:
    """Counts, matches, metrics inside the box and label histogram of the voxels in a screen rectangle.

    Returns the selection (JSON) and the world boxes around the selected voxels of each map.
    """
    out: dict[str, Any] = {"screen_min": list(screen_min), "screen_max": list(screen_max), "maps": []}
    boxes = []
    for cloud in clouds:
        m = cloud.latent_map
        pos = cloud.shown_positions()
        sel = np.zeros(m.n, bool)
        sel[cloud.rows] = rect_select(pos, camera, screen_min, screen_max)
        slot = slots[cloud.slot] if cloud.slot < len(slots) else None
        d = selection_summary(m, sel, slot, {"map_id": map_ids[cloud.slot] if cloud.slot < len(map_ids) else None,
                                             "name": cloud.name})
        if d["n_selected"]:
            p = m.positions[sel] + cloud.offset
            boxes.append((p.min(axis=0) - m.cell_size / 2, p.max(axis=0) + m.cell_size / 2))
        out["maps"].append(d)
    out["n_selected"] = sum(d["n_selected"] for d in out["maps"])
    return clean(out), boxes
