"""Exports of one session: PNG of its 3D view with the legend, PLY of its coloured voxels, CSV/JSON metrics.

:func:`build` makes the bytes; the server sends them as a download or writes them into the
export folder (:func:`save`, atomically, under a checked name).

The PNG is drawn on the server, without a browser (:func:`render_view`): the shown voxels'
visible cube faces in the colours the viewer draws (shaded as it shades them), seen through the
session's camera (the perspective its browser reported, else the oblique preset), rasterised by
the headless renderer of `lsm figure` (app/render: a numpy z-buffer, plus its eye-dome edge
darkening). So it works with no tab connected, at 1x/2x/4x of the view's size, with a
transparent background, and for both maps in compare mode (one picture, as the view shows them).
"""

from __future__ import annotations

import csv
import io
import json
import re
import tempfile
from pathlib import Path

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


def compose_png(rgba: np.ndarray, legend: dict | None, title: str, subtitle: str = "", *, scale: int = 1,
                transparent: bool = False) -> bytes:
    """The view's picture with a title bar and the legend (swatches or colour bar), text sized for
    the picture at 1x and scaled with it; ``transparent`` keeps the picture's alpha (else on white)."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(rgba, np.uint8), "RGBA")
    base = Image.new("RGBA", img.size, (255, 255, 255, 0 if transparent else 255))
    base.alpha_composite(img)
    w, h = base.size
    draw = ImageDraw.Draw(base)
    fs = max(12, min(22, w // scale // 60)) * scale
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
    (base if transparent else base.convert("RGB")).save(out, format="PNG", optimize=False)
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


SCALES = (1, 2, 4)
MAX_SIDE = 8192  # pixels of a PNG side


DEPTH = 1e-4  # depth's share of a face's size in the rasteriser's picture space (pixels)


def _pose(session: Session, aspect: float):
    """The camera of the picture: the session's (as its browser reported it), else the oblique preset."""
    from app.viewer.geometry import camera_looking_at

    pose = session.camera or session.scene.preset_pose("oblique", aspect=aspect)
    fov = float(pose.get("fov") or np.deg2rad(75.0))
    return camera_looking_at(pose["position"], pose["look_at"], pose.get("up") or (0.0, 0.0, 1.0), fov=fov,
                             aspect=aspect)


def _picture_space(corners: np.ndarray, pose, W: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    """Face corners (F, 4, 3) world -> (F, 4, 3) picture space of the rasteriser (x right and y up
    in pixels, depth times ``DEPTH``) under the perspective camera ``pose``; and which faces are in
    front of the camera. Straight edges stay straight under a perspective, so a face stays a quad."""
    from viser import transforms as vtf

    R = vtf.SO3(np.asarray(pose.wxyz, np.float64)).normalize().as_matrix()  # world_from_camera (OpenCV)
    p = (corners - np.asarray(pose.position)) @ R
    z = p[..., 2]
    front = (z > 1e-3).all(axis=1)
    zz = np.where(z > 1e-3, z, 1e-3)
    ty = np.tan(pose.fov / 2.0)
    tx = ty * W / H
    x = (0.5 + 0.5 * (p[..., 0] / zz) / tx) * W
    y_down = (0.5 + 0.5 * (p[..., 1] / zz) / ty) * H
    return np.stack([x, H - y_down, z * DEPTH], axis=-1), front


def render_view(session: Session, *, width: int = 1200, height: int = 800, scale: int = 1,
                transparent: bool = False) -> np.ndarray:
    """(height * scale, width * scale, 4) uint8 RGBA picture of what ``session`` shows (module docstring):
    its camera (position, look-at, vertical field of view) with the picture's aspect, so the
    picture is the view the browser shows, at any size.

    The rasteriser samples every face at the density its first face needs, so faces are drawn in
    groups of similar size on the picture (near faces are larger in a perspective), the nearest
    sample of any group winning. The background is the view's background colour (white by
    default), or alpha 0 with ``transparent``. Raises LSMError (409) when nothing is shown.
    """
    from app.render.raster import Frame, rasterise_splat
    from app.render.voxels import Camera, Faces, edge_darkening, visible_faces

    if scale not in SCALES:
        raise LSMError(f"scale must be one of {', '.join(map(str, SCALES))}", field="scale")
    W, H = int(width) * scale, int(height) * scale
    if not (16 <= W <= MAX_SIDE and 16 <= H <= MAX_SIDE):
        raise LSMError(f"a picture of {W} x {H} pixels: each side must be 16 to {MAX_SIDE}", field="scale")
    with session.lock:
        pose = _pose(session, W / H)
        parts = [(c.latent_map, c.rows, c.shown_positions(), c.shown_shaded_colors()) for c in session.scene.clouds]
        bg = session.scene.background or (255, 255, 255)
    parts = [p for p in parts if len(p[1])]
    if not parts:
        raise LSMError("nothing is shown in the 3D view", status=409)
    ahead = Camera("view", np.asarray(pose.look_at) - np.asarray(pose.position), np.asarray(pose.up))
    corners, colours = [], []
    for m, rows, pos, col in parts:
        f = visible_faces(m.indices[rows], pos, m.cell_size, ahead)
        corners.append(f.corners)
        colours.append(col[f.rows].astype(np.float64) / 255.0)
    pic, front = _picture_space(np.concatenate(corners), pose, W, H)
    colour = np.concatenate(colours)[front]
    pic = pic[front]
    frame = Frame(np.eye(3), np.zeros(3), 1.0, W, H)
    rgb = np.ones((H, W, 3))
    depth = np.full((H, W), np.inf)
    if len(pic):
        xy = pic[..., :2]
        size = np.maximum(np.linalg.norm(xy[:, 1] - xy[:, 0], axis=1), np.linalg.norm(xy[:, 3] - xy[:, 0], axis=1))
        group = np.floor(np.log(np.maximum(size, 0.25)) / np.log(1.4)).astype(np.int64)
        inside = ((xy[..., 0] > -size[:, None]) & (xy[..., 0] < W + size[:, None]) & (xy[..., 1] > -size[:, None])
                  & (xy[..., 1] < H + size[:, None])).any(axis=1)
        for g in np.unique(group[inside]):
            sel = np.flatnonzero(inside & (group == g))
            first = sel[np.argmax(size[sel])]  # the largest face first, its longest edge first
            sel = np.concatenate([[first], sel[sel != first]])
            c = pic[sel].copy()
            if np.linalg.norm(c[0, 3, :2] - c[0, 0, :2]) > np.linalg.norm(c[0, 1, :2] - c[0, 0, :2]):
                c[0] = c[0, [3, 0, 1, 2]]
            shaded, d = rasterise_splat(Faces(c, np.arange(len(sel)), np.ones(len(sel))), colour[sel], frame)
            nearer = d < depth
            rgb[nearer], depth[nearer] = shaded[nearer], d[nearer]
    depth = np.where(np.isfinite(depth), depth / DEPTH, np.inf)
    dark = edge_darkening(depth, scale=min(p[0].cell_size for p in parts))
    empty = ~np.isfinite(depth)
    out = np.empty((H, W, 4), np.uint8)
    out[..., :3] = np.where(empty[..., None], np.asarray(bg, float) / 255.0,
                            np.clip(rgb * dark[..., None], 0, 1)) * 255.0 + 0.5
    out[..., 3] = np.where(empty & transparent, 0, 255)
    return out


def build(session: Session, kind: str, *, width: int | None = None, height: int | None = None, scale: int = 1,
          transparent: bool = False) -> bytes:
    """The bytes of export ``kind`` of ``session``; the PNG at ``width`` x ``height`` (default: the
    size its browser reported, else 1200 x 800) times ``scale``, optionally transparent."""
    if kind == "png":
        cam = session.camera or {}
        w = int(width or cam.get("width") or 1200)
        h = int(height or cam.get("height") or 800)
        title, sub = titles(session)
        return compose_png(render_view(session, width=w, height=h, scale=scale, transparent=transparent),
                           session.legend, title, sub, scale=scale, transparent=transparent)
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


def save(folder: Path, stem: str, kind: str, data: bytes, *, overwrite: bool = False) -> Path:
    """Write ``data`` as ``<folder>/<stem>.<kind>`` atomically; the name cannot leave the folder.

    ``overwrite=False``: refuse (LSMError, 409) if the file exists, decided by the publishing
    ``os.link`` itself (``backend.io.atomic``), so a file that appears meanwhile is never replaced.
    """
    target = (Path(folder) / f"{stem}.{kind}").resolve()
    if target.parent != Path(folder).resolve():
        raise LSMError(f"invalid name {stem!r}", field="name")
    write_bytes_atomic(target, data, no_clobber=not overwrite, field="name")
    return target
