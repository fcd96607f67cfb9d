"""Exports of one session: PNG of its 3D view with the legend, PLY of its coloured voxels, CSV/JSON metrics.

:func:`build` makes the bytes; the server sends them as a download or writes them into the
export folder (:func:`save`, atomically, under a checked name).
"""

from __future__ import annotations

import csv
import io
import json
import re
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

from backend.errors import LSMError
from backend.io.atomic import write_bytes_atomic
from backend.jsonsafe import clean

from .session import Session

KINDS = ("png", "ply", "csv", "json")
MEDIA = {"png": "image/png", "ply": "application/octet-stream", "csv": "text/csv", "json": "application/json"}
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")


def check_name(name: str, *, field: str = "name") -> str:
    """A file name chosen by the user: letters, digits, '.', '_', '-'; no paths, no '..'."""
    if not isinstance(name, str) or not NAME_RE.match(name) or ".." in name:
        raise LSMError(f"invalid name {name!r}: use 1-100 letters, digits, '.', '_' or '-' "
                       f"(no '/', no '..')", field=field)
    return name


def default_stem(session: Session) -> str:
    """``<main map>_<query text>_<mode>`` (file-name safe), or the map id before a query."""
    with session.lock:
        q = session.query
        base = session.main_id + (f"_{re.sub(r'[^A-Za-z0-9]+', '-', q.text).strip('-')[:40]}_{q.mode}" if q else "")
    return re.sub(r"[^A-Za-z0-9._-]", "_", base)[:100] or "export"


def export_stem(session: Session, name: str | None) -> str:
    return check_name(name) if name else default_stem(session)


def metrics_rows(session: Session) -> list[dict]:
    """One row per shown map: map, method, encoder, cell size, query, mode, options, GT, counts, metrics."""
    s = session.summary()
    q = s.get("query") or {}
    rows = []
    for slot in s["slots"]:
        mt = slot.get("metrics") or {}
        info = slot["map"]
        rows.append({"map": slot["map_id"], "scene": info["scene"], "method": info["method"],
                     "encoder": info["encoder"], "cell_size": info["cell_size"], "simulated": info["simulated"],
                     "query": q.get("text"), "mode": q.get("mode"), "templates": q.get("templates"),
                     "threshold": q.get("threshold"), "gt": ";".join(slot.get("gt_labels") or []),
                     "n_voxels": slot["n_voxels"], "n_matches": slot.get("n_matches"),
                     **{k: mt.get(k) for k in ("tp", "fp", "fn", "tn", "precision", "recall", "f1", "iou")}})
    return rows


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # very old Pillow
        return ImageFont.load_default()


def compose_png(rgba: np.ndarray, legend: dict | None, title: str, subtitle: str = "") -> bytes:
    """The viewer's render on white with a title bar and the legend (swatches or colour bar)."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(rgba, np.uint8), "RGBA")
    base = Image.new("RGBA", img.size, (255, 255, 255, 255))
    base.alpha_composite(img)
    w, h = base.size
    draw = ImageDraw.Draw(base)
    fs = max(12, min(22, w // 60))
    f, fb = _font(fs), _font(int(fs * 1.15))
    pad = fs // 2
    draw.rectangle([0, 0, w, int(fs * 2.1) + (fs + 4 if subtitle else 0)], fill=(255, 255, 255, 225))
    draw.text((pad, pad), title, fill=(20, 20, 20, 255), font=fb)
    if subtitle:
        draw.text((pad, pad + int(fs * 1.5)), subtitle, fill=(90, 90, 90, 255), font=f)
    items = (legend or {}).get("items") or []
    cbar = (legend or {}).get("colorbar")
    rows = [(it.get("color"), it["label"] + (f"  {it['count']:,}" if it.get("count") is not None else ""))
            for it in items[:14] if it.get("color")]
    if rows or cbar:
        line = fs + 6
        box_h = len(rows) * line + (3 * line if cbar else 0) + pad * 2
        box_w = max([draw.textlength(t, font=f) for _, t in rows] + [fs * 14 if cbar else 0]) + fs * 2 + pad * 3
        x0, y0 = pad, h - box_h - pad
        draw.rounded_rectangle([x0, y0, x0 + box_w, y0 + box_h], radius=6, fill=(255, 255, 255, 230),
                               outline=(180, 180, 180, 255))
        y = y0 + pad
        for colour, text in rows:
            draw.rectangle([x0 + pad, y + 2, x0 + pad + fs, y + 2 + fs], fill=colour, outline=(60, 60, 60, 255))
            draw.text((x0 + pad * 2 + fs, y), text, fill=(20, 20, 20, 255), font=f)
            y += line
        if cbar:
            draw.text((x0 + pad, y), cbar.get("label", "score"), fill=(20, 20, 20, 255), font=f)
            y += line
            bw = int(box_w - 2 * pad)
            stops = [tuple(int(s[i:i + 2], 16) for i in (1, 3, 5)) for s in cbar["stops"]]
            for k in range(bw):
                t = k / max(bw - 1, 1) * (len(stops) - 1)
                a, b = stops[int(t)], stops[min(int(t) + 1, len(stops) - 1)]
                fr = t - int(t)
                c = tuple(int(round(a[i] + (b[i] - a[i]) * fr)) for i in range(3))
                draw.line([(x0 + pad + k, y), (x0 + pad + k, y + fs)], fill=c)
            y += fs + 2
            draw.text((x0 + pad, y), f"{cbar['min']:.3f}", fill=(20, 20, 20, 255), font=f)
            mx = f"{cbar['max']:.3f}"
            draw.text((x0 + pad + bw - draw.textlength(mx, font=f), y), mx, fill=(20, 20, 20, 255), font=f)
    out = io.BytesIO()
    base.convert("RGB").save(out, format="PNG", optimize=False)
    return out.getvalue()


def titles(session: Session) -> tuple[str, str]:
    """Title (maps, SIMULATED) and subtitle (query, mode, matches, F1) of a PNG export."""
    s = session.summary()
    names = [sl["map"]["name"] for sl in s["slots"]]
    sim = any(sl["map"]["simulated"] for sl in s["slots"])
    q = s.get("query")
    title = " | ".join(names) + ("  (SIMULATED)" if sim else "")
    if not q:
        return title, ""
    parts = []
    for sl in s["slots"]:
        f1 = (sl.get("metrics") or {}).get("f1")
        parts.append(f"{sl.get('n_matches', 0):,} matches" + (f", F1 {f1:.3f}" if f1 is not None else ""))
    return title, f"query '{q['text']}' - {q['mode']} mode, templates {q['templates']} - " + " | ".join(parts)


def build(session: Session, kind: str, *, render: Callable[[], np.ndarray] | None = None) -> bytes:
    """The bytes of export ``kind`` of ``session``; ``render()`` gives its 3D view (png only)."""
    if kind == "png":
        if render is None:
            raise LSMError("no viewer is running", status=409)
        title, sub = titles(session)
        return compose_png(render(), session.legend, title, sub)
    if kind == "ply":
        from backend.io.export import export_points

        with session.lock:  # every voxel of every shown map, in the colours its viewer clients have
            parts = [(c.positions, np.array(c.colors)) for c in session.scene.clouds]
        if not parts:
            raise LSMError("nothing is shown in the viewer", status=409)
        with tempfile.TemporaryDirectory(prefix="lsm-export-") as d:
            f = Path(d) / "voxels.ply"
            export_points(f, np.concatenate([p for p, _ in parts]), np.concatenate([c for _, c in parts]))
            return f.read_bytes()
    rows = metrics_rows(session)
    if kind == "json":
        return json.dumps(clean({"query": session.summary().get("query"), "rows": rows}), indent=2).encode()
    if kind == "csv":
        buf = io.StringIO()
        if rows:
            wr = csv.DictWriter(buf, fieldnames=list(rows[0]))
            wr.writeheader()
            for r in rows:
                wr.writerow({k: ("" if v is None else v) for k, v in r.items()})
        return buf.getvalue().encode()
    raise LSMError(f"unknown export kind {kind!r}; expected one of {', '.join(KINDS)}", field="kind")


def save(folder: Path, stem: str, kind: str, data: bytes, *, overwrite: bool = True) -> Path:
    """Write ``data`` as ``<folder>/<stem>.<kind>`` atomically; the name cannot leave the folder.

    ``overwrite=False``: refuse (LSMError, 409) if the file exists, decided by the publishing
    ``os.link`` itself (``backend.io.atomic``), so a file that appears meanwhile is never replaced.
    """
    target = (Path(folder) / f"{stem}.{kind}").resolve()
    if target.parent != Path(folder).resolve():
        raise LSMError(f"invalid name {stem!r}", field="name")
    write_bytes_atomic(target, data, no_clobber=not overwrite, field="name")
    return target
