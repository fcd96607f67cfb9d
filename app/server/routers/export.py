"""Exports: PNG of the 3D view with its legend, PLY of the coloured voxels, CSV/JSON of the metrics.

``GET /api/export/<file>`` returns the file as a download; ``POST /api/export`` writes it into
the server's export folder (atomically) under a validated name.
"""

from __future__ import annotations

import csv
import io
import json
import tempfile
from pathlib import Path

import numpy as np
from fastapi import APIRouter, Depends, Query
from fastapi.responses import Response

from backend.errors import LSMError
from backend.io.atomic import write_bytes_atomic

from . import models as M
from .deps import get_state
from .stats import clean

router = APIRouter(prefix="/api/export", tags=["export"])

MEDIA = {"png": "image/png", "ply": "application/octet-stream", "csv": "text/csv", "json": "application/json"}


# ----------------------------------------------------------------------------------- builders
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


def _titles(state) -> tuple[str, str]:
    s = state.summary()
    names = [sl["map"]["name"] for sl in s["slots"]]
    sim = any(sl["map"]["simulated"] for sl in s["slots"])
    q = s.get("query")
    title = " | ".join(names) + ("  (SIMULATED)" if sim else "")
    if q:
        parts = []
        for sl in s["slots"]:
            mt = sl.get("metrics") or {}
            f1 = mt.get("f1")
            parts.append(f"{sl.get('n_matches', 0):,} matches" + (f", F1 {f1:.3f}" if f1 is not None else ""))
        sub = f"query '{q['text']}' - {q['mode']} mode, templates {q['templates']} - " + " | ".join(parts)
    else:
        sub = ""
    return title, sub


def build(state, kind: str, *, width: int | None = None, height: int | None = None) -> bytes:
    if kind == "png":
        if state.viewer is None:
            raise LSMError("no viewer is running", status=409)
        try:
            rgba = state.viewer.render(width=width, height=height)
        except (RuntimeError, TimeoutError) as e:
            raise LSMError(f"could not render the 3D view: {e}", status=409) from None
        title, sub = _titles(state)
        return compose_png(rgba, state.legend(), title, sub)
    if kind == "ply":
        from backend.io.export import export_points

        parts = state.colours_now()
        if not parts:
            raise LSMError("nothing is shown in the viewer", status=409)
        pos = np.concatenate([p for _, p, _ in parts])
        col = np.concatenate([c for _, _, c in parts])
        with tempfile.TemporaryDirectory(prefix="lsm-export-") as d:
            f = Path(d) / "voxels.ply"
            export_points(f, pos, col)
            return f.read_bytes()
    rows = state.metrics_rows()
    if kind == "json":
        s = state.summary()
        return json.dumps(clean({"query": s.get("query"), "rows": rows}), indent=2).encode()
    if kind == "csv":
        buf = io.StringIO()
        if rows:
            wr = csv.DictWriter(buf, fieldnames=list(rows[0]))
            wr.writeheader()
            for r in rows:
                wr.writerow({k: ("" if v is None else v) for k, v in r.items()})
        return buf.getvalue().encode()
    raise LSMError(f"unknown export kind {kind!r}; expected png, ply, csv or json", field="kind")


def _download(data: bytes, kind: str, stem: str) -> Response:
    return Response(data, media_type=MEDIA[kind],
                    headers={"Content-Disposition": f'attachment; filename="{stem}.{kind}"'})


# ----------------------------------------------------------------------------------- routes
@router.get("/view.png", summary="PNG of the 3D view (the browser's render of its current camera) with a legend",
            response_class=Response, responses={200: {"content": {"image/png": {}}}})
def view_png(width: int | None = Query(None, ge=64, le=4096), height: int | None = Query(None, ge=64, le=4096),
             name: str | None = None, state=Depends(get_state)):
    stem = state.export_name(name, state.default_export_stem())
    return _download(build(state, "png", width=width, height=height), "png", stem)


@router.get("/voxels.ply", summary="PLY point cloud of the voxel centres in their current colours",
            response_class=Response)
def voxels_ply(name: str | None = None, state=Depends(get_state)):
    stem = state.export_name(name, state.default_export_stem())
    return _download(build(state, "ply"), "ply", stem)


@router.get("/metrics.csv", summary="The current query's metrics, one row per shown map", response_class=Response)
def metrics_csv(name: str | None = None, state=Depends(get_state)):
    stem = state.export_name(name, state.default_export_stem())
    return _download(build(state, "csv"), "csv", stem)


@router.get("/metrics.json", summary="The current query, its options and metrics", response_class=Response)
def metrics_json(name: str | None = None, state=Depends(get_state)):
    stem = state.export_name(name, state.default_export_stem())
    return _download(build(state, "json"), "json", stem)


@router.post("", response_model=M.ExportResponse, summary="Write an export into the server's export folder")
def save(req: M.ExportRequest, state=Depends(get_state)):
    stem = state.export_name(req.name, state.default_export_stem())
    data = build(state, req.kind, width=req.width, height=req.height)
    target = (state.export_dir / f"{stem}.{req.kind}").resolve()
    if target.parent != state.export_dir.resolve():
        raise LSMError(f"invalid name {req.name!r}", field="name")
    write_bytes_atomic(target, data)
    return {"kind": req.kind, "path": str(target), "bytes": len(data)}
