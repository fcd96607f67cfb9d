"""The 3D view: a viser scene with one point cloud of voxel centres per shown map.

Written in viser's own style: :class:`Viewer` owns a loopback-only ``viser.ViserServer``;
:meth:`Viewer.show` returns one small typed handle (:class:`MapCloud`) per map whose
``colors`` can be reassigned later; every option is keyword-only with a default that works.

Two maps are compared side by side in the *same* scene: the second cloud is translated along +x
next to the first, so one camera shows both and the views are synchronised by construction.

Pure helpers (no viser needed) colour voxels and find them from the viewer's pointer events:
:func:`ray_pick` (a click ray -> the nearest voxel along it) and :func:`rect_select`
(a screen rectangle under a camera -> the voxels whose centres project inside it).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable, Literal, Sequence

import numpy as np

from backend.latent_map import LatentMap

from .colours import (COLOUR_MODES, FN, FP, HIGHLIGHT, MATCH, NO_RGB, NON_MATCH, NOT_EVALUATED, SELECTION, TN,  # noqa: F401
                      TP, ColourBy, colour_confusion, colour_heat, colour_labels, colour_match, colour_rgb,
                      heat_lut, hex_of)


# ---------------------------------------------------------------------------------------------
# Geometry of pointer events

def ray_pick(positions: np.ndarray, origin: Sequence[float], direction: Sequence[float], *,
             cell_size: float) -> int | None:
    """Row of the first voxel cube (edge ``cell_size``, centred on ``positions``) the ray enters.

    Candidates are the voxels whose centre lies within the cube's circumradius of the ray; the
    exact ray / axis-aligned box (slab) test then picks the nearest entry. None when nothing is hit.
    """
    o = np.asarray(origin, np.float64)
    d = np.asarray(direction, np.float64)
    nd = np.linalg.norm(d)
    if not np.isfinite(nd) or nd == 0 or not np.all(np.isfinite(o)):
        return None
    d = d / nd
    rel = positions - o
    t = rel @ d
    perp2 = np.einsum("ij,ij->i", rel, rel) - t * t
    r = 0.5 * np.sqrt(3.0) * cell_size
    cand = np.flatnonzero((t > -r) & (perp2 <= r * r))
    if cand.size == 0:
        return None
    h = cell_size / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (positions[cand] - h - o) * inv
        t2 = (positions[cand] + h - o) * inv
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    t_in = np.minimum(t1, t2).max(axis=1)
    t_out = np.maximum(t1, t2).min(axis=1)
    hit = (t_in <= t_out) & (t_out > 0)
    if not hit.any():
        return None
    k = np.flatnonzero(hit)
    return int(cand[k[np.argmin(np.maximum(t_in[k], 0.0))]])


@dataclass(frozen=True)
class CameraPose:
    """A camera as viser reports it: OpenCV convention (x right, y down, z forward)."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float]
    wxyz: tuple[float, float, float, float]
    fov: float  # vertical field of view, radians
    aspect: float  # width / height
    width: int
    height: int
    timestamp: float = 0.0

    def as_dict(self) -> dict:
        return {"position": list(self.position), "look_at": list(self.look_at), "up": list(self.up),
                "fov": self.fov, "aspect": self.aspect, "width": self.width, "height": self.height}


def camera_looking_at(position: Sequence[float], look_at: Sequence[float], up: Sequence[float] = (0, 0, 1), *,
                      fov: float = np.deg2rad(75.0), aspect: float = 1.0, width: int = 0, height: int = 0) -> CameraPose:
    """A :class:`CameraPose` from position, look-at point and up vector (OpenCV axes, as viser's)."""
    p = np.asarray(position, np.float64)
    z = np.asarray(look_at, np.float64) - p
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    if np.linalg.norm(x) < 1e-9:  # looking along the up vector: pick any right direction
        x = np.cross(z, [0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)  # world_from_camera
    w = np.sqrt(max(1e-12, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    q = (w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w))
    if w < 1e-3:  # numerically safer branch for 180-degree rotations
        k = int(np.argmax(np.diag(R)))
        i, j = (k + 1) % 3, (k + 2) % 3
        s = np.sqrt(max(1e-12, 1 + R[k, k] - R[i, i] - R[j, j])) * 2
        v = [0.0, 0.0, 0.0]
        v[k] = s / 4
        v[i] = (R[i, k] + R[k, i]) / s
        v[j] = (R[j, k] + R[k, j]) / s
        q = ((R[j, i] - R[i, j]) / s, *v)
    return CameraPose(tuple(p), tuple(float(v) for v in look_at), tuple(float(v) for v in up),
                      tuple(float(v) for v in q), float(fov), float(aspect), int(width), int(height), 0.0)


def _rotation(wxyz: Sequence[float]) -> np.ndarray:
    w, x, y, z = (float(v) for v in wxyz)
    n = np.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def project(positions: np.ndarray, cam: CameraPose) -> tuple[np.ndarray, np.ndarray]:
    """Screen coordinates (N, 2) in [0, 1] (OpenCV image convention) and depth (N,)."""
    R = _rotation(cam.wxyz)  # world_from_camera
    p = (positions - np.asarray(cam.position)) @ R  # camera coordinates
    z = p[:, 2]
    ty = np.tan(cam.fov / 2.0)
    tx = ty * cam.aspect
    with np.errstate(divide="ignore", invalid="ignore"):
        u = 0.5 + 0.5 * (p[:, 0] / z) / tx
        v = 0.5 + 0.5 * (p[:, 1] / z) / ty
    return np.stack([u, v], axis=1), z


def rect_select(positions: np.ndarray, cam: CameraPose, screen_min: Sequence[float],
                screen_max: Sequence[float]) -> np.ndarray:
    """Boolean (N,) mask of voxels in front of the camera whose centres project into the rectangle."""
    uv, z = project(positions, cam)
    lo = np.minimum(screen_min, screen_max)
    hi = np.maximum(screen_min, screen_max)
    return (z > 0) & (uv[:, 0] >= lo[0]) & (uv[:, 0] <= hi[0]) & (uv[:, 1] >= lo[1]) & (uv[:, 1] <= hi[1])


# ---------------------------------------------------------------------------------------------
# viser scene

@dataclass
class MapCloud:
    """Handle of one map's point cloud in the scene.

    ``positions`` and ``colors`` cover every voxel of the map (N rows); the cloud shows the
    voxels of ``rows`` (all of them unless a height cut hides some, e.g. the ceiling).
    """

    slot: int
    name: str
    latent_map: LatentMap
    offset: np.ndarray  # world translation of this map
    _viewer: "Viewer"
    _cloud: object
    _label: object | None = None
    _colors: np.ndarray | None = None
    _rows: np.ndarray | None = None

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) world positions of the voxel centres (map positions + offset)."""
        return self._viewer._world_positions[self.slot]

    @property
    def rows(self) -> np.ndarray:
        """Rows of the voxels the cloud shows (after the height cut)."""
        return self._rows if self._rows is not None else np.arange(self.latent_map.n)

    @property
    def colors(self) -> np.ndarray:
        """(N, 3) uint8 colours of every voxel (hidden ones included)."""
        return self._colors

    @colors.setter
    def colors(self, value: np.ndarray) -> None:
        value = np.ascontiguousarray(value, dtype=np.uint8)
        if value.shape != (self.latent_map.n, 3):
            raise ValueError(f"colours must be ({self.latent_map.n}, 3), got {value.shape}")
        with self._viewer._lock:
            self._colors = value
            self._cloud.colors = value if self._rows is None else value[self._rows]  # type: ignore[attr-defined]

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.positions
        return p.min(axis=0), p.max(axis=0)


def ceiling_cut(clouds: Sequence["MapCloud"]) -> float | None:
    """World height just below the ceiling of the shown maps (from their GT labels), or None."""
    cuts = []
    for c in clouds:
        m = c.latent_map
        if m.labels is None:
            continue
        lab = m.label_set.find("ceiling")
        if lab is None:
            continue
        z = c.positions[m.labels == lab, 2]
        if z.size >= 50:
            cuts.append(float(np.percentile(z, 5)) - 0.5 * m.cell_size)
    return min(cuts) if cuts else None


class Viewer:
    """A loopback-only viser server showing voxel maps as point clouds.

    Example::

        viewer = Viewer()
        (cloud,) = viewer.show([m])
        cloud.colors = colour_match(mask)
        viewer.set_camera("oblique")
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 0, gap: float = 1.0,
                 point_scale: float = 1.0, verbose: bool = False) -> None:
        import viser

        self._server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self._lock = threading.RLock()
        self._gap = float(gap)
        self._point_scale = float(point_scale)
        self._clouds: list[MapCloud] = []
        self._world_positions: list[np.ndarray] = []
        self._overlays: dict[str, object] = {}
        self._click_cbs: list[Callable[[int, tuple, tuple], None]] = []
        self._rect_cbs: list[Callable[[int, tuple, tuple, CameraPose | None], None]] = []
        self._camera_cbs: list[Callable[[int, CameraPose], None]] = []
        self._cameras: dict[int, CameraPose] = {}
        self._pending_pose: dict | None = None
        self._cut: float | None = None
        self._stopped = False
        srv = self._server
        srv.gui.configure_theme(show_logo=False, show_share_button=False, dark_mode=False)
        srv.gui.main_panel.minimize()
        srv.scene.set_up_direction("+z")
        srv.scene.world_axes.visible = False

        @srv.on_client_connect
        def _(client) -> None:
            @client.camera.on_update
            def _(cam) -> None:
                pose = self._pose_of(cam)
                with self._lock:
                    self._cameras[client.client_id] = pose
                for cb in list(self._camera_cbs):
                    cb(client.client_id, pose)

            with self._lock:
                pending = self._pending_pose
            if pending is not None:
                pose = pending["pose"]
                if pending.get("preset"):
                    cam = client.camera
                    pose = self.preset_pose(pending["preset"], fov=float(cam.fov), aspect=float(cam.aspect))
                self._apply_pose(client, **pose)

        @srv.on_client_disconnect
        def _(client) -> None:
            with self._lock:
                self._cameras.pop(client.client_id, None)

        @srv.scene.on_click()
        def _(event) -> None:
            for cb in list(self._click_cbs):
                cb(event.client_id, tuple(event.ray_origin), tuple(event.ray_direction))

        @srv.scene.on_rect_select(modifier="shift")
        def _(event) -> None:
            with self._lock:
                cam = self._cameras.get(event.client_id)
            try:
                cam = self._pose_of(event.client.camera)
            except Exception:  # camera not reported yet
                pass
            for cb in list(self._rect_cbs):
                cb(event.client_id, tuple(event.screen_min), tuple(event.screen_max), cam)

    # -------------------------------------------------------------- properties
    @property
    def port(self) -> int:
        """The port viser really bound (it moves on if the requested one is busy)."""
        return int(self._server.get_port())

    @property
    def host(self) -> str:
        return self._server.get_host()

    @property
    def clouds(self) -> list[MapCloud]:
        with self._lock:
            return list(self._clouds)

    @property
    def n_clients(self) -> int:
        return len(self._server.get_clients())

    # -------------------------------------------------------------- callbacks
    def on_click(self, func: Callable[[int, tuple, tuple], None]) -> Callable:
        """``func(client_id, ray_origin, ray_direction)`` on every plain click (thread pool)."""
        self._click_cbs.append(func)
        return func

    def on_rect_select(self, func: Callable[[int, tuple, tuple, CameraPose | None], None]) -> Callable:
        """``func(client_id, screen_min, screen_max, camera)`` on every shift-drag box."""
        self._rect_cbs.append(func)
        return func

    def on_camera(self, func: Callable[[int, CameraPose], None]) -> Callable:
        self._camera_cbs.append(func)
        return func

    # -------------------------------------------------------------- scene content
    def show(self, maps: Sequence[LatentMap], *, names: Sequence[str] | None = None,
             colors: Sequence[np.ndarray] | None = None, reset_camera: bool = True,
             cut: float | Literal["auto", "keep"] | None = "keep") -> list[MapCloud]:
        """Replace the scene with one point cloud per map, side by side along +x.

        ``cut``: hide voxels above this world height; ``"auto"`` hides the ceiling (from the GT
        labels, when there are any), ``"keep"`` keeps the current cut, None shows everything.
        """
        names = list(names) if names is not None else [m.name for m in maps]
        srv = self._server
        with self._lock:
            self.clear_overlays()
            for c in self._clouds:
                c._cloud.remove()  # type: ignore[attr-defined]
                if c._label is not None:
                    c._label.remove()  # type: ignore[attr-defined]
            self._clouds, self._world_positions = [], []
            x_next = None
            ref_min = None
            placed = []
            for slot, m in enumerate(maps):
                p = m.positions
                lo = p.min(axis=0)
                if slot == 0:
                    off = np.zeros(3)
                    ref_min = lo
                else:
                    off = np.array([x_next - lo[0], ref_min[1] - lo[1], ref_min[2] - lo[2]])
                world = (p + off).astype(np.float64)
                x_next = float(world[:, 0].max()) + self._gap + m.cell_size
                col = colors[slot] if colors is not None else np.full((m.n, 3), 200, np.uint8)
                placed.append((m, off, world, np.ascontiguousarray(col, np.uint8)))
                self._world_positions.append(world)
            if cut == "auto":
                probe = [MapCloud(k, names[k], m, off, self, None, None, col) for k, (m, off, _, col) in
                         enumerate(placed)]
                self._cut = ceiling_cut(probe)
            elif cut != "keep":
                self._cut = None if cut is None else float(cut)
            for slot, (m, off, world, col) in enumerate(placed):
                rows = None if self._cut is None else np.flatnonzero(world[:, 2] <= self._cut)
                cloud = self._add_cloud(slot, m, world, col, rows)
                label = None
                if len(maps) > 1:
                    top = world.max(axis=0)
                    z_top = min(float(top[2]), self._cut) if self._cut is not None else float(top[2])
                    label = srv.scene.add_label(f"/labels/m{slot}", names[slot],
                                                position=(float(world[:, 0].mean()), float(top[1]) + 0.3, z_top + 0.3),
                                                anchor="bottom-center")
                self._clouds.append(MapCloud(slot, names[slot], m, off, self, cloud, label, col, rows))
            clouds = list(self._clouds)
        if reset_camera:
            self.set_camera("oblique")
        return clouds

    def z_range(self) -> tuple[float, float] | None:
        b = self.bounds()
        return None if b is None else (float(b[0][2]), float(b[1][2]))

    def _add_cloud(self, slot: int, m: LatentMap, world: np.ndarray, colors: np.ndarray, rows: np.ndarray | None):
        pts = world if rows is None else world[rows]
        col = colors if rows is None else colors[rows]
        if len(pts) == 0:  # viser needs at least one point; park it out of sight
            pts, col = world[:1] * 0 - 1e6, colors[:1]
        return self._server.scene.add_point_cloud(
            f"/maps/m{slot}", np.ascontiguousarray(pts, np.float32), np.ascontiguousarray(col, np.uint8),
            point_size=m.cell_size * self._point_scale, point_shape="square", precision="float32",
            point_shading="flat")

    @property
    def cut(self) -> float | None:
        """World height above which voxels are hidden (None: everything shown)."""
        return self._cut

    def set_cut(self, z: float | None) -> float | None:
        """Hide the voxels above world height ``z`` (e.g. the ceiling); None shows everything."""
        with self._lock:
            self._cut = None if z is None else float(z)
            for c in self._clouds:
                world = self._world_positions[c.slot]
                rows = None if self._cut is None else np.flatnonzero(world[:, 2] <= self._cut)
                c._rows = rows
                c._cloud = self._add_cloud(c.slot, c.latent_map, world, c._colors, rows)
        self._server.flush()
        return self._cut

    def set_colors(self, slot: int, colors: np.ndarray) -> None:
        with self._lock:
            cloud = self._clouds[slot]
        cloud.colors = colors

    def flush(self) -> None:
        self._server.flush()

    def highlight(self, key: str, slot: int, rows: np.ndarray, *, color: Sequence[int] = HIGHLIGHT,
                  text: str | None = None, scale: float = 1.25) -> None:
        """Draw the given voxels of one map again, slightly larger, in a highlight colour."""
        with self._lock:
            self.remove_overlay(key)
            if slot >= len(self._clouds) or len(rows) == 0:
                return
            c = self._clouds[slot]
            rows = np.asarray(rows)
            if self._cut is not None:
                rows = rows[self._world_positions[slot][rows, 2] <= self._cut]
                if len(rows) == 0:
                    return
            pts = self._world_positions[slot][rows]
            h = self._server.scene.add_point_cloud(
                f"/overlay/{key}", pts.astype(np.float32), np.asarray(color, np.uint8),
                point_size=c.latent_map.cell_size * self._point_scale * scale, point_shape="square",
                precision="float32", point_shading="flat")
            self._overlays[key] = h
            if text:
                top = pts.max(axis=0)
                self._overlays[key + ":label"] = self._server.scene.add_label(
                    f"/overlay/{key}_label", text, position=(float(pts[:, 0].mean()), float(pts[:, 1].mean()),
                                                             float(top[2]) + 0.15), anchor="bottom-center")

    def show_boxes(self, key: str, boxes: Sequence[tuple[np.ndarray, np.ndarray]], *,
                   color: Sequence[int] = SELECTION, thickness: float = 3.0) -> None:
        """Draw axis-aligned wireframe boxes (min corner, max corner) in world coordinates."""
        with self._lock:
            self.remove_overlay(key)
            if not boxes:
                return
            segs = []
            for lo, hi in boxes:
                c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
                for a in range(8):
                    for b in range(a + 1, 8):
                        if bin(a ^ b).count("1") == 1:
                            segs.append([c[a], c[b]])
            self._overlays[key] = self._server.scene.add_line_segments(
                f"/overlay/{key}", np.asarray(segs, np.float32), colors=np.asarray(color, np.uint8),
                thickness=thickness, thickness_units="screen")

    def remove_overlay(self, key: str) -> None:
        with self._lock:
            for k in (key, key + ":label"):
                h = self._overlays.pop(k, None)
                if h is not None:
                    h.remove()  # type: ignore[attr-defined]

    def clear_overlays(self) -> None:
        with self._lock:
            for k in list(self._overlays):
                self._overlays.pop(k).remove()  # type: ignore[attr-defined]

    # -------------------------------------------------------------- camera
    @staticmethod
    def _pose_of(cam) -> CameraPose:
        return CameraPose(tuple(float(v) for v in cam.position), tuple(float(v) for v in cam.look_at),
                          tuple(float(v) for v in cam.up_direction), tuple(float(v) for v in cam.wxyz),
                          float(cam.fov), float(cam.aspect), int(cam.image_width), int(cam.image_height),
                          float(cam.update_timestamp))

    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        with self._lock:
            if not self._world_positions:
                return None
            lo = np.min([p.min(axis=0) for p in self._world_positions], axis=0)
            hi = np.max([p.max(axis=0) for p in self._world_positions], axis=0)
        return lo, hi

    def preset_pose(self, preset: Literal["top", "oblique", "reset"] = "oblique", *,
                    fov: float = np.deg2rad(75.0), aspect: float = 1.6) -> dict:
        """Position, look-at and up vector of a camera preset framing every shown map.

        ``fov`` is the vertical field of view (radians) and ``aspect`` width / height of the browser's view.
        """
        b = self.bounds()
        if b is None:
            return {"position": (3.0, -3.0, 3.0), "look_at": (0.0, 0.0, 0.0), "up": (0.0, 0.0, 1.0)}
        lo, hi = b
        c = (lo + hi) / 2.0
        ext = np.maximum(hi - lo, 0.5)
        tv = np.tan(fov / 2.0)
        th = tv * max(aspect, 1e-3)
        if preset == "top":
            dist = 1.06 * max(ext[0] / 2.0 / th, ext[1] / 2.0 / tv) + ext[2] / 2.0
            pos = c + np.array([0.0, -1e-3 * dist, dist])
            return {"position": tuple(pos), "look_at": tuple(c), "up": (0.0, 0.0, 1.0)}
        direction = np.array([-0.25, -0.8, 0.85])
        direction /= np.linalg.norm(direction)
        radius = float(np.linalg.norm(ext)) / 2.0
        dist = 1.0 * radius / np.sin(min(np.arctan(tv), np.arctan(th)))
        pos = c + direction * dist
        return {"position": tuple(pos), "look_at": tuple(c), "up": (0.0, 0.0, 1.0)}

    def set_camera(self, preset: Literal["top", "oblique", "reset"] | None = "oblique", *,
                   position: Sequence[float] | None = None, look_at: Sequence[float] | None = None,
                   up: Sequence[float] | None = None) -> dict:
        """Move every connected camera (and the initial camera of new clients) to a preset or pose."""
        if position is not None and look_at is not None:
            pose = {"position": tuple(float(v) for v in position), "look_at": tuple(float(v) for v in look_at),
                    "up": tuple(float(v) for v in (up if up is not None else (0, 0, 1)))}
        else:
            latest = self.latest_camera()
            if latest is not None:
                pose = self.preset_pose(preset or "oblique", fov=latest[1].fov, aspect=latest[1].aspect)
            else:
                pose = self.preset_pose(preset or "oblique")
        with self._lock:
            self._pending_pose = {"pose": pose, "preset": None if position is not None and look_at is not None
                                  else (preset or "oblique")}
        ic = self._server.initial_camera
        ic.position = pose["position"]
        ic.look_at = pose["look_at"]
        ic.up = pose["up"]
        for client in self._server.get_clients().values():
            self._apply_pose(client, **pose)
        self._server.flush()
        return {k: list(v) for k, v in pose.items()}

    @staticmethod
    def _apply_pose(client, *, position, look_at, up) -> None:
        try:
            with client.atomic():
                client.camera.up_direction = up
                client.camera.position = position
                client.camera.look_at = look_at
        except (AssertionError, ValueError):  # camera not reported yet / degenerate pose
            pass

    def cameras(self) -> dict[int, CameraPose]:
        with self._lock:
            return dict(self._cameras)

    def latest_camera(self) -> tuple[int, CameraPose] | None:
        cams = self.cameras()
        if not cams:
            return None
        cid = max(cams, key=lambda k: cams[k].timestamp)
        return cid, cams[cid]

    def wait_for_client(self, timeout: float = 10.0) -> bool:
        t0 = time.time()
        while time.time() - t0 < timeout:
            if self.cameras():
                return True
            time.sleep(0.05)
        return False

    def render(self, *, width: int | None = None, height: int | None = None,
               timeout: float = 20.0) -> np.ndarray:
        """Ask the most recently active browser to render its current camera: (H, W, 4) uint8 RGBA."""
        latest = self.latest_camera()
        if latest is None:
            raise RuntimeError("no browser is showing the 3D view; open the dashboard first")
        cid, cam = latest
        client = self._server.get_clients().get(cid)
        if client is None:
            raise RuntimeError("the browser showing the 3D view has disconnected")
        w = int(width or cam.width or 800)
        h = int(height or cam.height or 600)
        img = client.get_render(h, w, transport_format="png", timeout=timeout)
        if img.ndim == 3 and img.shape[2] == 3:
            img = np.concatenate([img, np.full(img.shape[:2] + (1,), 255, np.uint8)], axis=2)
        return img

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        self._server.stop()
