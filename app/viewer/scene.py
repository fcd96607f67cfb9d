"""The 3D view: one loopback viser server, and scenes that are local to the clients showing them.

Written in viser's own style: :class:`Viewer` owns a ``viser.ViserServer`` bound to 127.0.0.1;
:meth:`Viewer.scene` returns a :class:`Scene` and :meth:`Scene.show` one small typed handle
(:class:`MapCloud`) per map whose ``colors`` can be reassigned later; every option is
keyword-only with a default that works.

Every node a scene adds is client-local (``client.scene``): a dashboard session's clouds, pick
highlight, selection boxes, labels and camera reach that session's browser tabs only, and each
client keeps its own handles. What is heavy is shared: the voxel centres of a map (one float32
array per map, :class:`~app.viewer.geometry.GeometryCache`) are handed to every client's point
cloud as the same array; a scene owns only its colours ((N, 3) uint8 per shown map).

A browser's viser client connects its websocket at the path of its own page: the dashboard
loads it at ``/viewer/s/<session>/``, proxies the socket to ``/s/<session>`` here, and
:meth:`Viewer.client_session` reads the session back from that path.

Two maps are compared side by side in the same scene: the second cloud is translated along +x
next to the first (a node position, not a copy of its points), so one camera shows both.

The look (:meth:`Scene.set_style`): voxels are shaded by default (each colour times the voxel's
light from its neighbours' occupancy, :func:`~app.viewer.geometry.voxel_shade`: the colours a
scene keeps, and the PLY export, stay unshaded), a point-size factor and a background colour.
Shaded points rather than lit instanced cubes (``add_batched_meshes_simple``, 12 triangles a
voxel): the shading is a per-voxel colour computed once per map, drawn by the same one point
cloud as flat colours, so the first picture costs what it did: 3.5 s against 49 s for the cubes
at 135k voxels in headless Chromium's software WebGL (docs/dashboard.md).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Literal, Sequence

import numpy as np
import viser

from backend.errors import LSMError
from backend.latent_map import LatentMap

from .colours import HIGHLIGHT, SELECTION
from .geometry import CameraPose, GeometryCache, MapGeometry, box_segments, budget_rows, grid_rows, pack_points, project

__all__ = ["DEFAULT_POINTS", "MapCloud", "Scene", "Viewer", "background_thread", "ceiling_cut", "check_budget",
           "client_request_path",
           "pose_of", "session_of_path", "share_points", "SESSION_RE"]

log = logging.getLogger("lsm.viewer")

SESSION_RE = re.compile(r"^[A-Za-z0-9_-]{8,64}$")
_SESSION_PATH = re.compile(r"^/s/([A-Za-z0-9_-]{8,64})/?$")

Preset = Literal["top", "oblique", "reset"]
DEFAULT_POINTS = 500_000  # the point budget: at most this many voxels drawn per map (`lsm serve --points`)
MIN_POINTS, MAX_POINTS = 1_000, 20_000_000
CHUNK = 50_000  # detail points per node of a progressive refinement
OVERVIEW_SHARE = 0.6  # of the budget: the overview; the rest: matches beyond it, then the detail looked at
ZOOM_SHARE = 0.6  # a camera that sees less than this share of a map's shown voxels gets them refined
PLACE_S = 3.0  # a client's camera reports count this long after the scene moved it, even if not at its pose
BACKGROUND_NICE = 5  # background threads (refinements, warm-ups) yield the CPU to requests and the browser


def background_thread(nice: int = BACKGROUND_NICE) -> None:
    """Lower the calling thread's CPU priority by ``nice`` (Linux schedules threads one by one; elsewhere, or
    without the right, nothing changes): work nobody waits for yet (a refinement, a warm-up) then runs on
    what requests, the viewer's socket and, on a shared machine, a browser leave of the CPU."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + int(nice)))
    except (AttributeError, OSError):
        pass


_REFINER = ThreadPoolExecutor(max_workers=2, thread_name_prefix="lsm-refine",
                              initializer=background_thread)  # never on a request's thread


def _background(fn: Callable, *args) -> None:
    """Run ``fn(*args)`` on the refiner's threads; an error is logged (a future's exception is otherwise lost)."""
    def done(f) -> None:
        e = f.exception()
        if e is not None:
            log.error("3D view background work %s failed", getattr(fn, "__name__", fn), exc_info=e)
    _REFINER.submit(fn, *args).add_done_callback(done)


def check_budget(points: Any) -> int:
    """The point budget as an int, or the LSMError of a bad one (names the CLI option and the API field)."""
    try:
        n = int(points)
        ok = n == points and MIN_POINTS <= n <= MAX_POINTS
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise LSMError(f"the point budget must be a whole number of points from {MIN_POINTS:,} to {MAX_POINTS:,}, "
                       f"got {points!r}", field="points")
    return n
_ALL = frozenset({"clouds", "labels", "overlays", "camera"})
_SHAPE = frozenset({"clouds", "labels", "overlays"})
_OVERLAYS = frozenset({"overlays"})


# ---------------------------------------------------------------------------------------------
# viser internals (one place, so that a viser upgrade fails loudly here; tests/test_server_api.py)

def client_request_path(server: Any, client_id: int) -> str:
    """The path of the websocket request viser client ``client_id`` connected with (e.g. ``/s/<sid>``).

    viser 1.1 keeps each live connection (a ``websockets`` ServerConnection, whose ``request``
    is the opening handshake) in ``server._websock_server._live_connections``; nothing public
    exposes it. Raises ``LookupError`` for a client that is not connected (any more) and
    ``RuntimeError`` when viser's internals changed.
    """
    try:
        live = server._websock_server._live_connections
    except AttributeError:
        raise RuntimeError(f"viser {viser.__version__}: ViserServer._websock_server._live_connections is gone; "
                           f"update app.viewer.scene.client_request_path") from None
    try:
        conn = live[client_id]
    except KeyError:
        raise LookupError(f"viser client {client_id} is not connected") from None
    path = getattr(getattr(conn, "request", None), "path", None)
    if not isinstance(path, str):
        raise RuntimeError(f"viser {viser.__version__}: a live connection has no request.path; "
                           f"update app.viewer.scene.client_request_path")
    return path


def share_points(handle: Any, points: np.ndarray) -> None:
    """Let a point cloud handle keep ``points`` itself instead of its private copy.

    viser 1.1 copies every array of a node into its handle (``AssignablePropsBase.__init__``):
    for a client-local cloud that is a copy of the map's voxel centres per client (12 bytes per
    voxel). The scenes never assign ``points`` again (a cut re-adds the node), so the handle can
    hold the shared, never-modified array. Raises ``RuntimeError`` when viser's internals changed.
    """
    try:
        props = handle._impl.props
        old = props.points
    except AttributeError:
        raise RuntimeError(f"viser {viser.__version__}: a point cloud handle has no _impl.props.points; "
                           f"update app.viewer.scene.share_points") from None
    if not (isinstance(old, np.ndarray) and old.shape == points.shape and old.dtype == points.dtype):
        raise RuntimeError(f"viser {viser.__version__}: a point cloud handle keeps its points differently; "
                           f"update app.viewer.scene.share_points")
    props.points = points


def session_of_path(path: str) -> str | None:
    """The session id in a viewer websocket path ``/s/<sid>`` (query string ignored), else None."""
    m = _SESSION_PATH.match(path.partition("?")[0])
    return m.group(1) if m else None


def pose_of(cam: Any) -> CameraPose:
    """A :class:`CameraPose` from a viser ``CameraHandle``."""
    return CameraPose(tuple(float(v) for v in cam.position), tuple(float(v) for v in cam.look_at),
                      tuple(float(v) for v in cam.up_direction), tuple(float(v) for v in cam.wxyz),
                      float(cam.fov), float(cam.aspect), int(cam.image_width), int(cam.image_height),
                      float(cam.update_timestamp))


# ---------------------------------------------------------------------------------------------
# scenes

@dataclass
class MapCloud:
    """Handle of one map's point cloud in a :class:`Scene`.

    ``colors`` covers every voxel of the map (N rows); the cloud shows the voxels of ``rows``
    (all of them unless a height cut hides some, e.g. the ceiling). Assigning ``colors``
    recolours the cloud in every client showing the scene.

    Under a point budget (:meth:`Scene.set_budget`) the clients draw a subset of ``rows``
    (:meth:`drawn_rows`): an overview (``_drawn``), the query's matches missing from it
    (``_extra``) and full-resolution chunks of the region looked at (``_detail``), each its own
    client-local node; picking and selections use ``rows`` and ``shown_positions`` (every voxel
    below the cut), never the drawn subset.
    """

    slot: int
    name: str
    latent_map: LatentMap
    offset: np.ndarray  # world translation of this map
    _scene: "Scene"
    _geom: MapGeometry
    _colors: np.ndarray
    _rows: np.ndarray | None = None
    _points: np.ndarray | None = None  # shown voxel centres, map coordinates (shared array)
    _drawn: np.ndarray | None = None  # rows of the overview node (None: every shown voxel is drawn)
    _drawn_points: np.ndarray | None = None  # their centres (shared by the scenes drawing the same overview)
    _extra: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # matches beyond the overview
    _detail: list = field(default_factory=list)  # full-resolution chunks (rows) of the region looked at
    _keep: np.ndarray | None = None  # (N,) bool: voxels that must be drawn (the query's matches)
    _colver: int = 0  # bumped with every recolour: a client's node with an older version gets new colours

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) float64 world positions of every voxel centre (computed, not stored)."""
        return self._geom.points.astype(np.float64) + self.offset

    @property
    def rows(self) -> np.ndarray:
        """Rows of the voxels the cloud shows (after the height cut)."""
        return self._rows if self._rows is not None else np.arange(self.latent_map.n)

    def shown_positions(self) -> np.ndarray:
        """(len(rows), 3) float64 world positions of the shown voxels."""
        return self._points.astype(np.float64) + self.offset

    @property
    def colors(self) -> np.ndarray:
        """(N, 3) uint8 colours of every voxel (hidden ones included)."""
        return self._colors

    @colors.setter
    def colors(self, value: np.ndarray) -> None:
        self._scene.set_colors(self.slot, value)

    def _shown_colors(self) -> np.ndarray:
        """The colours the clients draw: the shown voxels', times their light when the scene is shaded."""
        col = self._colors if self._rows is None else self._colors[self._rows]
        if not self._scene.shaded:
            return col
        shade = self._geom.shade if self._rows is None else self._geom.shade[self._rows]
        return (col * shade[:, None]).astype(np.uint8)

    def shown_shaded_colors(self) -> np.ndarray:
        """(len(rows), 3) uint8: what the viewer draws for the shown voxels (for still pictures)."""
        return self._shown_colors()

    def _node_colors(self, rows: np.ndarray | None) -> np.ndarray:
        """The colours clients draw for map ``rows`` (None: the shown voxels): only those are sent."""
        if rows is None:
            return self._shown_colors()
        col = self._colors[rows]
        if not self._scene.shaded:
            return col
        return (col * self._geom.shade_of(rows)[:, None]).astype(np.uint8)

    def drawn_rows(self) -> np.ndarray:
        """Rows of every voxel the clients draw (overview, matches beyond it, detail chunks)."""
        base = self.rows if self._drawn is None else self._drawn
        return np.concatenate([np.asarray(base, np.int64), self._extra, *self._detail])

    @property
    def n_drawn(self) -> int:
        base = (len(self._rows) if self._rows is not None else self.latent_map.n) if self._drawn is None \
            else len(self._drawn)
        return base + len(self._extra) + sum(len(d) for d in self._detail)

    def _nodes(self) -> list[tuple[str, np.ndarray | None, np.ndarray | None]]:
        """(node name, map rows or None for all shown, shared points or None) of every node this cloud
        draws: the base node's points are a shared array of the map (a cut's, an overview's), the
        others' are taken from the map's centres when sent."""
        base = f"/maps/m{self.slot}"
        if self._drawn is None:
            out = [(base, None, self._points)]
        else:
            out = [(base, self._drawn, self._drawn_points)]
        if len(self._extra):
            out.append((base + "_matches", self._extra, None))
        for k, d in enumerate(self._detail):
            out.append((base + f"_detail{k}", d, None))
        return out

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._geom.lo + self.offset, self._geom.hi + self.offset


@dataclass
class _Overlay:
    kind: Literal["points", "label", "lines"]
    args: dict = field(default_factory=dict)


class Scene:
    """What one audience sees: point clouds, map names, overlays and a camera, client-local.

    ``audience()`` returns the viser clients showing the scene (a dashboard session's own tabs
    and those of its followers). The scene remembers its content so that :meth:`attach` can
    replay it to a client that joins later (a reload, a follower); :meth:`detach` removes that
    client's nodes again.
    """

    def __init__(self, audience: Callable[[], Iterable[Any]] = lambda: (), *, geometry: GeometryCache | None = None,
                 point_scale: float = 1.0, cameras: Callable[[Iterable[Any]], CameraPose | None] | None = None,
                 gap: float = 1.0, points: int = DEFAULT_POINTS) -> None:
        self._audience = audience
        self._budget = check_budget(points)
        self._focus: dict[int, np.ndarray] = {}  # slot -> rows looked at (box selection, zoom)
        self._refine_gen = 0  # a newer refinement (or a new plan) makes a running one stop
        self._look_pose: CameraPose | None = None
        self._look_busy = False
        self._geometry = geometry or GeometryCache()
        self._point_scale = float(point_scale)
        self._latest_camera = cameras or (lambda clients: None)
        self._gap = float(gap)
        self._lock = threading.RLock()
        self._clouds: list[MapCloud] = []
        self._labels: dict[str, dict] = {}
        self._overlays: dict[str, _Overlay] = {}
        self._cut: float | None = None
        self._camera: dict | None = None  # {"pose": {...}} or {"preset": name}
        self._handles: dict[int, tuple[Any, dict[str, Any]]] = {}  # client id -> (client, node name -> handle)
        self._placed: set[int] = set()  # clients at the scene's camera (their reports are looked through)
        self._placing: dict[int, tuple[np.ndarray, float]] = {}  # client id -> (position moved to, when)
        self._sent: dict[int, dict[str, _Overlay]] = {}  # client id -> overlay node name -> the overlay it shows
        self._shaded = True
        self._background: tuple[int, int, int] | None = None  # None: viser's own (white)
        self._closed = False

    # -------------------------------------------------------------- content
    @property
    def clouds(self) -> list[MapCloud]:
        with self._lock:
            return list(self._clouds)

    @property
    def cut(self) -> float | None:
        """World height above which voxels are hidden (None: everything shown)."""
        return self._cut

    def show(self, maps: Sequence[LatentMap], *, names: Sequence[str] | None = None,
             colors: Sequence[np.ndarray] | None = None, reset_camera: bool = True,
             cut: float | Literal["auto", "keep"] | None = "keep") -> list[MapCloud]:
        """Replace the scene with one point cloud per map, side by side along +x.

        ``cut``: hide voxels above this world height; ``"auto"`` hides the ceiling (from the GT
        labels, when there are any), ``"keep"`` keeps the current cut, None shows everything.
        """
        names = list(names) if names is not None else [m.name for m in maps]
        with self._lock:
            self._overlays.clear()
            self._labels.clear()
            clouds: list[MapCloud] = []
            x_next = 0.0
            ref_min = None
            for slot, m in enumerate(maps):
                g = self._geometry(m)
                if slot == 0:
                    off = np.zeros(3)
                    ref_min = g.lo
                else:
                    off = np.array([x_next - g.lo[0], ref_min[1] - g.lo[1], ref_min[2] - g.lo[2]])
                x_next = float(g.hi[0] + off[0]) + self._gap + m.cell_size
                col = colors[slot] if colors is not None else np.full((m.n, 3), 200, np.uint8)
                clouds.append(MapCloud(slot, names[slot], m, off, self, g, self._check_colors(m, col)))
            self._clouds = clouds
            self._focus.clear()
            if cut == "auto":
                self._cut = ceiling_cut(clouds)
            elif cut != "keep":
                self._cut = None if cut is None else float(cut)
            self._apply_cut()
            self._place_labels()
            if reset_camera:
                self._camera = {"preset": "oblique"}
            self._send_all(_ALL if reset_camera else _SHAPE)
            return list(clouds)

    def _check_colors(self, m: LatentMap, value: np.ndarray) -> np.ndarray:
        value = np.ascontiguousarray(value, dtype=np.uint8)
        if value.shape != (m.n, 3):
            raise ValueError(f"colours must be ({m.n}, 3), got {value.shape}")
        return value

    def _apply_cut(self) -> None:
        for c in self._clouds:
            z = None if self._cut is None else self._cut - float(c.offset[2])
            c._rows, c._points = c._geom.below(z)
            self._plan(c)
        self._refine()

    def _plan(self, c: MapCloud) -> bool:
        """Choose what ``c``'s clients draw under the budget; True when the overview node changed.

        A map whose shown voxels fit the budget is drawn whole. Otherwise the overview (shared:
        :meth:`MapGeometry.overview`, every label kept) takes ``OVERVIEW_SHARE`` of the budget; the
        rest is kept for the query's matches the overview lacks (their own small node, ``_extra``:
        a query sends colours and a few points, not the overview again) and then for the detail
        of the region looked at. Matches that do not fit the rest get an overview built around
        them instead (every match drawn, or a downsample of them keeping their extent when they
        alone exceed the budget). Detail chunks are dropped (:meth:`_refine` sends them again).
        """
        old = c._drawn
        c._detail = []
        n_shown = len(c._rows) if c._rows is not None else c.latent_map.n
        empty = np.zeros(0, np.int64)
        if n_shown <= self._budget:
            c._drawn, c._drawn_points, c._extra = None, None, empty
            return old is not None
        z = None if self._cut is None else self._cut - float(c.offset[2])
        reserve = self._budget - _overview_points(self._budget)
        base, base_pts = c._geom.overview(z, self._budget - reserve)
        extra = empty
        if c._keep is not None:
            want = c._keep if z is None else c._keep & (c._geom.points[:, 2] <= round(float(z), 6))
            inb = np.zeros(c.latent_map.n, bool)
            inb[base] = True
            extra = np.flatnonzero(want & ~inb)
            if len(extra) > reserve:
                g = c._geom
                drawn = budget_rows(g.indices, g.labels, self._budget, rows=c._rows, keep=want)
                same = old is not None and len(old) == len(drawn) and np.array_equal(old, drawn)
                if not same:
                    c._drawn, c._drawn_points = drawn, np.ascontiguousarray(g.points[drawn])
                c._extra = empty
                return not same
        c._extra = extra
        changed = old is not base
        c._drawn, c._drawn_points = base, base_pts
        return changed

    def _place_labels(self) -> None:
        self._labels.clear()
        if len(self._clouds) < 2:
            return
        for c in self._clouds:
            lo, hi = c.bounds
            z_top = min(float(hi[2]), self._cut) if self._cut is not None else float(hi[2])
            self._labels[f"/labels/m{c.slot}"] = {"text": c.name, "position": (
                float((lo[0] + hi[0]) / 2), float(hi[1]) + 0.3, z_top + 0.3)}

    def set_cut(self, z: float | None) -> float | None:
        """Hide the voxels above world height ``z`` (e.g. the ceiling); None shows everything."""
        with self._lock:
            self._cut = None if z is None else float(z)
            self._overlays.clear()
            self._apply_cut()
            self._place_labels()
            self._send_all(_SHAPE)
            return self._cut

    def auto_cut(self) -> float | None:
        """The cut that hides the ceiling of the shown maps (None without ceiling labels)."""
        return ceiling_cut(self.clouds)

    def set_colors(self, slot: int, colors: np.ndarray, *, keep: np.ndarray | None | Literal["same"] = "same") -> None:
        """Recolour the cloud of ``slot`` in every client showing the scene.

        ``keep``: (N,) bool voxels that stay drawn under the point budget (the query's matches;
        None: no query; ``"same"``: unchanged). Only the colours of the drawn voxels are sent;
        when the matches change, the node of the matches beyond the overview is sent again (and
        the overview itself when they do not fit beside it).
        """
        with self._lock:
            cloud = self._clouds[slot]
            colors = self._check_colors(cloud.latent_map, colors)
            same_colours = colors is cloud._colors or np.array_equal(colors, cloud._colors)
            cloud._colors = colors
            replan = not (isinstance(keep, str) and keep == "same")
            if replan:
                new = None if keep is None else np.asarray(keep, bool)
                same = (new is None and cloud._keep is None) or (
                    new is not None and cloud._keep is not None and np.array_equal(new, cloud._keep))
                replan = not same
                cloud._keep = new
            if same_colours and not replan:
                return  # e.g. a tab showing its map again: nothing to send
            # the colours of what the clients draw now go out first, on their own (a few bytes per drawn
            # voxel): the points a new plan adds (matches beyond the overview, a new overview) follow
            self._recolour_nodes(cloud)
            if replan:
                self.flush()
                self._plan(cloud)
                self._refine()  # sends the nodes that changed (with the new colours); the others stay

    def _recolour_nodes(self, c: MapCloud) -> None:
        """Send new colours to every node of ``c`` in every client (the points stay)."""
        c._colver += 1
        nodes = [(name, c._node_colors(rows)) for name, rows, _ in c._nodes()]
        self._send_colours(c, nodes)

    def _send_colours(self, c: MapCloud, nodes: list) -> None:
        for cid, (_, handles) in self._handles.items():
            sent = self._sent.setdefault(cid, {})
            for name, col in nodes:
                h = handles.get(name)
                if h is not None:
                    h.colors = col if len(col) else c._colors[:1]
                    if name in sent:
                        sent[name] = (sent[name][0], c._colver)

    # -------------------------------------------------------------- the point budget
    @property
    def budget(self) -> int:
        """At most this many points per map are drawn (an overview beyond it; :meth:`set_budget`)."""
        return self._budget

    def set_budget(self, points: int) -> int:
        """Draw at most ``points`` voxels per map: a map with more is drawn as an overview subsample."""
        with self._lock:
            points = check_budget(points)
            if points != self._budget:
                self._budget = points
                for c in self._clouds:
                    self._plan(c)
                self._send_all(frozenset({"clouds"}))
                self._refine()
            return self._budget

    def points_state(self) -> dict:
        """What the clients draw: ``{"budget", "shown", "total", "overview", "detail"}`` over the shown maps."""
        with self._lock:
            total = sum(c.latent_map.n for c in self._clouds)
            shown = sum(c.n_drawn for c in self._clouds)
            return {"budget": self._budget, "shown": int(shown), "total": int(total),
                    "overview": any(c._drawn is not None for c in self._clouds),
                    "detail": int(sum(len(d) for c in self._clouds for d in c._detail))}

    def set_focus(self, slot: int, rows: np.ndarray | None) -> None:
        """Draw the voxels ``rows`` of map ``slot`` (a box selection, the view of a zoomed camera) at full
        resolution, progressively, on top of the overview; None drops the detail again."""
        with self._lock:
            if slot >= len(self._clouds):
                return
            if rows is None or len(rows) == 0:
                if self._focus.pop(slot, None) is None:
                    return
            else:
                self._focus[slot] = np.unique(np.asarray(rows, np.int64))
            self._refine()

    def look(self, pose: CameraPose, client_id: int | None = None) -> None:
        """A client's camera moved: refine what its view frustum shows (at most one computation at a time,
        on a worker thread, with the latest pose; a camera that sees most of a map drops the detail).

        ``client_id``: the client that reported it. A client the scene has not placed at its camera
        yet (a tab that just connected reports viser's default camera first) is not looked through:
        its default camera sees a corner of the house, which would send detail the preset's view
        (moments later) drops again, in the middle of the first picture."""
        with self._lock:
            if client_id is not None and self._camera is not None and not self._arrived(client_id, pose):
                return
            self._look_pose = pose
            if self._look_busy or not any(c._drawn is not None for c in self._clouds):
                return
            self._look_busy = True
        _background(self._look_worker)

    def _arrived(self, client_id: int, pose: CameraPose) -> bool:
        """Whether ``pose`` is a client's own view: after the scene moved its camera (caller holds the lock),
        once a report is at the pose it was moved to (viser moves it in a short transition, and reports
        sent before the move can arrive after it), or ``PLACE_S`` after the move whatever it reports."""
        placing = self._placing.get(client_id)
        if placing is None:
            return client_id in self._placed
        target, since = placing
        p = np.asarray(pose.position, np.float64)
        scale = max(float(np.linalg.norm(target - np.asarray(pose.look_at, np.float64))), 1e-6)
        if float(np.linalg.norm(p - target)) > 0.01 * scale and time.monotonic() - since < PLACE_S:
            return False
        del self._placing[client_id]
        self._placed.add(client_id)
        return True

    def _look_worker(self) -> None:
        while True:
            with self._lock:
                pose, self._look_pose = self._look_pose, None
                if pose is None or self._closed:
                    self._look_busy = False
                    return
                clouds = [c for c in self._clouds if c._drawn is not None]
            for c in clouds:
                try:
                    # zoomed in? told by the overview (a uniform sample of the shown voxels, 5-10x fewer);
                    # only then is every shown voxel projected, for the rows to refine
                    ov = c._drawn_points
                    inside = _in_view(ov.astype(np.float64) + c.offset, pose) if ov is not None else None
                    zoomed = inside is None or int(inside.sum()) < ZOOM_SHARE * len(inside)
                    if zoomed:
                        inside = _in_view(c.shown_positions(), pose)
                except Exception:  # noqa: BLE001 - a degenerate camera
                    continue
                n_in = int(inside.sum())
                zoomed = n_in < ZOOM_SHARE * len(inside)
                new = np.asarray(c.rows, np.int64)[inside] if zoomed and n_in else None
                with self._lock:
                    if c not in self._clouds:
                        continue
                    old = self._focus.get(c.slot)
                    if new is None:
                        if old is None:
                            continue
                        self._focus.pop(c.slot, None)
                    else:
                        if old is not None and len(np.intersect1d(old, new, assume_unique=True)) \
                                >= 0.9 * max(len(old), len(new)):
                            continue  # about the same region (an orbit, a small pan): what is sent stays
                        self._focus[c.slot] = new
                    self._refine()

    def _refine(self) -> None:
        """Start sending the detail chunks of the focused regions (a worker thread; caller holds the lock).

        For each focused map: the focused voxels not drawn yet, at most what the budget leaves
        beside the overview and the matches (a voxel-grid downsample of them beyond it), in chunks of ``CHUNK`` in a seeded random order,
        so the first chunk already covers the region coarsely and each next one makes it finer.
        Each chunk is its own client-local node. A newer plan or focus stops a running refinement.
        """
        self._refine_gen += 1
        gen = self._refine_gen
        for c in self._clouds:
            if c._detail:
                c._detail = []
        self._send_all(frozenset({"clouds"}))  # the dropped chunks go
        if not self._focus:
            return
        _background(self._refine_worker, gen, dict(self._focus))

    def _refine_worker(self, gen: int, focus: dict[int, np.ndarray]) -> None:
        for slot, rows in focus.items():
            with self._lock:
                if gen != self._refine_gen or slot >= len(self._clouds):
                    return
                c = self._clouds[slot]
                if c._drawn is None:
                    continue
                drawn = np.zeros(c.latent_map.n, bool)
                drawn[c._drawn] = True
                drawn[c._extra] = True
                shown = np.zeros(c.latent_map.n, bool)
                shown[c.rows] = True
            todo = rows[shown[rows] & ~drawn[rows]]
            cap = self._budget - len(c._drawn) - len(c._extra)
            if len(todo) > cap:
                todo = grid_rows(c._geom.indices, todo, cap)
            order = todo[np.random.default_rng(0).permutation(len(todo))]
            for k in range(0, len(order), CHUNK):
                chunk = np.sort(order[k:k + CHUNK])
                if self._shaded:
                    c._geom.shade_of(chunk, background=True)  # before the lock: a query never waits for it
                with self._lock:
                    if gen != self._refine_gen or c not in self._clouds:
                        return
                    c._detail.append(chunk)
                    self._send_all(frozenset({"clouds"}))

    # -------------------------------------------------------------- look
    @property
    def shaded(self) -> bool:
        return self._shaded

    @property
    def point_scale(self) -> float:
        return self._point_scale

    @property
    def background(self) -> tuple[int, int, int] | None:
        return self._background

    def set_style(self, *, point_scale: float | None = None, shaded: bool | None = None,
                  background: Sequence[int] | None | Literal["keep"] = "keep") -> dict:
        """Change the look for every client: point size (times the cell size), shading, background.

        Only what changed is sent: a point size or a recolour to the existing cloud handles (no
        points are sent again), a background as a one-pixel image. Returns :meth:`style`.
        """
        with self._lock:
            resize = point_scale is not None and float(point_scale) != self._point_scale
            recolour = shaded is not None and bool(shaded) != self._shaded
            if point_scale is not None:
                self._point_scale = float(point_scale)
            if shaded is not None:
                self._shaded = bool(shaded)
            repaint = background != "keep" and background != self._background
            if repaint:
                self._background = None if background is None else tuple(int(v) for v in background)
            if recolour:
                for c in self._clouds:
                    self._recolour_nodes(c)
            for client, handles in list(self._handles.values()):
                try:
                    for c in self._clouds:
                        for name, _, _ in c._nodes():
                            h = handles.get(name)
                            if h is not None and resize:
                                h.point_size = c.latent_map.cell_size * self._point_scale
                    if repaint:
                        self._paint_background(client)
                    client.flush()
                except Exception as e:  # noqa: BLE001 - a client that went away must not break the others
                    log.warning("viewer client %s: could not restyle (%s)", client.client_id, e)
            return self.style()

    def style(self) -> dict:
        bg = self._background
        return {"point_scale": self._point_scale, "shaded": self._shaded,
                "background": None if bg is None else "#%02x%02x%02x" % bg}

    def _paint_background(self, client: Any) -> None:
        bg = self._background
        client.scene.set_background_image(None if bg is None else np.full((2, 2, 3), bg, np.uint8), format="png")

    def flush(self) -> None:
        for client in self._clients():
            client.flush()

    def z_range(self) -> tuple[float, float] | None:
        b = self.bounds()
        return None if b is None else (float(b[0][2]), float(b[1][2]))

    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        with self._lock:
            if not self._clouds:
                return None
            lo = np.min([c.bounds[0] for c in self._clouds], axis=0)
            hi = np.max([c.bounds[1] for c in self._clouds], axis=0)
        return lo, hi

    # -------------------------------------------------------------- overlays
    def highlight(self, key: str, slot: int, rows: np.ndarray, *, color: Sequence[int] = HIGHLIGHT,
                  text: str | None = None, scale: float = 1.25) -> None:
        """Draw the given voxels of one map again, slightly larger, in a highlight colour."""
        with self._lock:
            self._drop_overlay(key)
            if slot >= len(self._clouds) or len(rows) == 0:
                self._send_all(_OVERLAYS)
                return
            c = self._clouds[slot]
            pts = c._geom.points[np.asarray(rows)].astype(np.float64) + c.offset
            if self._cut is not None:
                pts = pts[pts[:, 2] <= self._cut]
            if len(pts):
                self._overlays[key] = _Overlay("points", {
                    "points": pts.astype(np.float32), "colors": np.asarray(color, np.uint8),
                    "point_size": c.latent_map.cell_size * self._point_scale * scale})
                if text:
                    self._overlays[key + ":label"] = _Overlay("label", {
                        "text": text, "position": (float(pts[:, 0].mean()), float(pts[:, 1].mean()),
                                                   float(pts[:, 2].max()) + 0.15)})
            self._send_all(_OVERLAYS)

    def show_boxes(self, key: str, boxes: Sequence[tuple[np.ndarray, np.ndarray]], *,
                   color: Sequence[int] = SELECTION, thickness: float = 3.0) -> None:
        """Draw axis-aligned wireframe boxes (min corner, max corner) in world coordinates."""
        with self._lock:
            self._drop_overlay(key)
            if boxes:
                self._overlays[key] = _Overlay("lines", {"points": box_segments(boxes),
                                                         "colors": np.asarray(color, np.uint8),
                                                         "thickness": float(thickness)})
            self._send_all(_OVERLAYS)

    def remove_overlay(self, key: str) -> None:
        with self._lock:
            self._drop_overlay(key)
            self._send_all(_OVERLAYS)

    def clear_overlays(self) -> None:
        with self._lock:
            self._overlays.clear()
            self._send_all(_OVERLAYS)

    def _drop_overlay(self, key: str) -> None:
        self._overlays.pop(key, None)
        self._overlays.pop(key + ":label", None)

    # -------------------------------------------------------------- camera
    def preset_pose(self, preset: Preset = "oblique", *, fov: float = np.deg2rad(75.0), aspect: float = 1.6) -> dict:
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
        else:
            direction = np.array([-0.25, -0.8, 0.85])
            direction /= np.linalg.norm(direction)
            radius = float(np.linalg.norm(ext)) / 2.0
            pos = c + direction * radius / np.sin(min(np.arctan(tv), np.arctan(th)))
        return {"position": tuple(float(v) for v in pos), "look_at": tuple(float(v) for v in c),
                "up": (0.0, 0.0, 1.0)}

    def set_camera(self, preset: Preset | None = "oblique", *, position: Sequence[float] | None = None,
                   look_at: Sequence[float] | None = None, up: Sequence[float] | None = None) -> dict:
        """Move the camera of every client showing the scene (and of clients joining later)."""
        if position is not None and look_at is not None:
            pose = {"position": tuple(float(v) for v in position), "look_at": tuple(float(v) for v in look_at),
                    "up": tuple(float(v) for v in (up if up is not None else (0, 0, 1)))}
            spec = {"pose": pose}
        else:
            latest = self._latest_camera(self._clients())
            pose = self.preset_pose(preset or "oblique", **({"fov": latest.fov, "aspect": latest.aspect}
                                                            if latest is not None else {}))
            spec = {"preset": preset or "oblique"}
        with self._lock:
            self._camera = spec
        for client in self._clients():
            self._apply_camera(client, spec)
            client.flush()
        return {k: list(v) for k, v in pose.items()}

    def mirror_camera(self, pose: dict, clients: Iterable[Any]) -> None:
        """Move ``clients`` to ``pose`` (``position``, ``look_at``, ``up``: a presenter's camera shown to its
        followers); clients joining later start there too."""
        spec = {"pose": {k: tuple(float(v) for v in (pose.get(k) or (0, 0, 1))) for k in ("position", "look_at", "up")}}
        with self._lock:
            self._camera = spec
        for client in clients:
            self._apply_camera(client, spec)
            client.flush()

    def _apply_camera(self, client: Any, spec: dict | None, *, retry: bool = True) -> bool:
        """Move ``client``'s camera to ``spec``. A client that has not reported its camera yet (a tab
        that just opened) cannot be moved: it is moved on its first camera report instead, so a new
        tab never stays on viser's default camera."""
        if spec is None:
            return True
        if not self._move(client, spec):
            if retry:
                self._apply_on_first_report(client)
            return False
        return True

    def _apply_on_first_report(self, client: Any) -> None:
        done = threading.Event()

        def apply() -> None:
            if done.is_set():
                return
            with self._lock:
                spec = self._camera
            if self._closed or self._move(client, spec):
                done.set()
                with contextlib.suppress(Exception):
                    client.flush()

        try:
            client.camera.on_update(lambda _cam: apply())
        except Exception:  # noqa: BLE001 - the client is gone
            return
        apply()  # it may have reported between the failed move and the registration

    def _move(self, client: Any, spec: dict | None) -> bool:
        if spec is None:
            return True
        if "preset" in spec:
            try:
                cam = client.camera
                pose = self.preset_pose(spec["preset"], fov=float(cam.fov), aspect=float(cam.aspect))
            except Exception:  # noqa: BLE001 - camera not reported yet
                pose = self.preset_pose(spec["preset"])
        else:
            pose = spec["pose"]
        try:
            if not client.camera.update_timestamp:  # the browser has not reported its camera yet
                return False
            with client.atomic():
                client.camera.up_direction = pose["up"]
                client.camera.position = pose["position"]
                client.camera.look_at = pose["look_at"]
        except (AssertionError, ValueError, RuntimeError):  # camera not reported yet / degenerate / gone
            return False
        with self._lock:
            self._placing[client.client_id] = (np.asarray(pose["position"], np.float64), time.monotonic())
        return True

    # -------------------------------------------------------------- clients
    def _clients(self) -> list[Any]:
        return [] if self._closed else list(self._audience())

    def attach(self, client: Any, *, camera: bool = True) -> None:
        """Show the whole scene to ``client`` (it joined the audience)."""
        with self._lock:
            if self._closed:
                return
            self._send(client, _ALL if camera else _SHAPE)
        client.flush()

    def detach(self, client: Any) -> None:
        """Remove this scene's nodes from ``client`` (it left the audience but stays connected)."""
        with self._lock:
            _, handles = self._handles.pop(client.client_id, (None, {}))
            self._sent.pop(client.client_id, None)
            self._placed.discard(client.client_id)
            self._placing.pop(client.client_id, None)
        for h in handles.values():
            try:
                h.remove()
            except Exception:  # noqa: BLE001 - the client is gone already
                pass
        try:
            client.flush()
        except Exception:  # noqa: BLE001
            pass

    def forget(self, client_id: int) -> None:
        """A client disconnected: drop its handles (viser removed its nodes with it)."""
        with self._lock:
            self._handles.pop(client_id, None)
            self._sent.pop(client_id, None)
            self._placed.discard(client_id)
            self._placing.pop(client_id, None)

    @property
    def n_clients(self) -> int:
        """Clients that have this scene's nodes."""
        with self._lock:
            return len(self._handles)

    def close(self) -> None:
        """Remove every node of the scene from every client that has them; the scene stays empty."""
        with self._lock:
            self._closed = True
            self._clouds, self._overlays, self._labels = [], {}, {}
            clients = [c for c, _ in self._handles.values()]
        for client in clients:
            self.detach(client)

    def _send_all(self, parts: frozenset) -> None:
        """Bring every client of the audience to the scene's state (caller holds the lock)."""
        for client in self._clients():
            self._send(client, parts)
            client.flush()

    def _send(self, client: Any, parts: frozenset) -> None:
        """Make ``client``'s nodes of the given parts equal the scene's (caller holds the lock).

        parts: ``clouds`` (the heavy part: every shown point), ``labels`` (map names),
        ``overlays`` (pick highlight, selection boxes), ``camera``.
        """
        want: dict[str, Callable[[], Any]] = {}
        shows: dict[str, Any] = {}  # nodes a client shows already are not sent again (overlays, cloud nodes)
        recolour: dict[str, tuple[MapCloud, Any]] = {}  # cloud nodes it shows with older colours
        if "clouds" in parts:
            for c in self._clouds:
                for name, rows, pts in c._nodes():
                    want[name] = (lambda c=c, name=name, rows=rows, pts=pts: self._add_cloud(client, c, name, rows, pts))
                    shows[name] = (pts if rows is None else rows, c._colver)  # the object: identity says "same"
                    recolour[name] = (c, rows)
            if self._background is not None and client.client_id not in self._handles:
                self._paint_background(client)  # a client that joins: the scene's background
        if "labels" in parts:
            for name, spec in self._labels.items():
                want[name] = (lambda name=name, spec=spec: client.scene.add_label(
                    name, spec["text"], position=spec["position"], anchor="bottom-center"))
        if "overlays" in parts:
            for key, ov in self._overlays.items():
                name = "/overlay/" + key.replace(":", "_")
                want[name] = (lambda name=name, ov=ov: self._add_overlay(client, name, ov))
                shows[name] = ov
        prefixes = tuple(p for part, p in (("clouds", "/maps/"), ("labels", "/labels/"), ("overlays", "/overlay/"))
                         if part in parts)
        handles = self._handles.setdefault(client.client_id, (client, {}))[1]
        sent = self._sent.setdefault(client.client_id, {})
        try:
            for name in [n for n in handles if n.startswith(prefixes) and n not in want]:
                handles.pop(name).remove()
                sent.pop(name, None)
            for name, add in want.items():
                if name in handles and name in shows and sent.get(name) is shows[name]:
                    continue  # e.g. a projector selection of 100k voxels is not sent again with each pick
                if name in recolour and name in handles and isinstance(sent.get(name), tuple) \
                        and sent[name][0] is shows[name][0]:
                    if sent[name][1] != shows[name][1]:  # same points, older colours: only the colours go
                        c, rows = recolour[name]
                        col = c._node_colors(rows)
                        handles[name].colors = col if len(col) else c._colors[:1]
                        sent[name] = shows[name]
                    continue
                handles[name] = add()  # same name: viser replaces the node
                sent.pop(name, None)
                if name in shows:
                    sent[name] = shows[name]
            if "camera" in parts:
                self._apply_camera(client, self._camera)
        except Exception as e:  # noqa: BLE001 - a client that disconnects mid-way must not break the others
            log.warning("viewer client %s: could not update its scene (%s: %s)", client.client_id,
                        e.__class__.__name__, e)
            self._handles.pop(client.client_id, None)
            self._sent.pop(client.client_id, None)

    def _add_cloud(self, client: Any, c: MapCloud, name: str, rows: np.ndarray | None,
                   pts: np.ndarray | None) -> Any:
        """One node of ``c``: the points of map ``rows`` (None: every shown voxel) with their colours.

        ``pts``: the node's points when they are a shared array of the map (packed once for every
        client and scene: :meth:`MapGeometry.packed`), else None (taken from the map's centres and
        packed here). Packed: relative to their centre (the node's position), float16 when that keeps
        them within an eighth of a voxel (:func:`~app.viewer.geometry.pack_points`)."""
        col = c._node_colors(rows)
        if pts is not None:
            centre, arr = c._geom.packed(pts)
        else:
            centre, arr = pack_points(c._geom.points[rows], c.latent_map.cell_size)
        if len(arr) == 0:  # viser needs at least one point; park it out of sight
            centre, arr, col = np.zeros(3), np.full((1, 3), -1e6, np.float32), c._colors[:1]
        h = client.scene.add_point_cloud(
            name, arr, col, position=tuple(float(v) for v in c.offset + centre),
            point_size=c.latent_map.cell_size * self._point_scale, point_shape="square",
            precision="float16" if arr.dtype == np.float16 else "float32", point_shading="flat")
        share_points(h, arr)
        return h

    def _add_overlay(self, client: Any, name: str, ov: _Overlay) -> Any:
        a = ov.args
        if ov.kind == "points":
            return client.scene.add_point_cloud(name, a["points"], a["colors"], point_size=a["point_size"],
                                                point_shape="square", precision="float32", point_shading="flat")
        if ov.kind == "label":
            return client.scene.add_label(name, a["text"], position=a["position"], anchor="bottom-center")
        return client.scene.add_line_segments(name, a["points"], colors=a["colors"], thickness=a["thickness"],
                                              thickness_units="screen")


def _overview_points(budget: int) -> int:
    """The points of a map's overview under ``budget`` (the rest is kept for matches and detail)."""
    return int(budget * OVERVIEW_SHARE)


def _in_view(positions: np.ndarray, pose: CameraPose) -> np.ndarray:
    """(N,) bool: the positions inside the camera's view frustum."""
    uv, depth = project(positions, pose)
    return (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= 1)


def ceiling_cut(clouds: Sequence[MapCloud]) -> float | None:
    """World height just below the ceiling of the shown maps (from their GT labels), or None."""
    cuts = [c._geom.ceiling_z + float(c.offset[2]) for c in clouds if c._geom.ceiling_z is not None]
    return min(cuts) if cuts else None


# ---------------------------------------------------------------------------------------------
# the server

class Viewer:
    """A loopback-only viser server; each client belongs to the session in its websocket path.

    Example (one scene shown to every client)::

        viewer = Viewer()
        scene = viewer.scene()
        (cloud,) = scene.show([m])
        cloud.colors = colour_match(mask)
        scene.set_camera("top")

    Callbacks (``on_connect``, ``on_click``, ...) get the client's session id (None for a client
    opened without one, e.g. at the plain ``/viewer/``) and run on worker threads.
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 0, point_scale: float = 1.0,
                 geometry: GeometryCache | None = None, verbose: bool = False, points: int = DEFAULT_POINTS) -> None:
        self._server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.point_scale = float(point_scale)
        self.points = check_budget(points)  # the point budget new scenes start with (`lsm serve --points`)
        self.geometry = geometry or GeometryCache()
        self._lock = threading.Lock()
        self._clients: dict[int, tuple[str | None, Any]] = {}
        self._cameras: dict[int, CameraPose] = {}
        self._broadcast: list[Scene] = []
        self._connect_cbs: list[Callable[[str | None, Any], None]] = []
        self._disconnect_cbs: list[Callable[[str | None, Any], None]] = []
        self._click_cbs: list[Callable[[str | None, int, tuple, tuple], None]] = []
        self._rect_cbs: list[Callable[[str | None, int, tuple, tuple, CameraPose | None], None]] = []
        self._camera_cbs: list[Callable[[str | None, int, CameraPose], None]] = []
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="lsm-viewer")
        self._stopped = False
        srv = self._server
        srv.gui.configure_theme(show_logo=False, show_share_button=False, dark_mode=False)
        srv.gui.main_panel.minimize()
        srv.scene.set_up_direction("+z")
        srv.scene.world_axes.visible = False

        srv.on_client_connect(self._on_viser_connect)
        srv.on_client_disconnect(self._on_viser_disconnect)
        srv.scene.on_click()(self._on_viser_click)
        srv.scene.on_rect_select(modifier="shift")(self._on_viser_rect)

    # -------------------------------------------------------------- viser's events
    async def _on_viser_connect(self, client) -> None:
        """On viser's event loop, while the handshake's connection is live: read the client's session."""
        try:
            sid = session_of_path(client_request_path(self._server, client.client_id))
        except LookupError:
            return
        with self._lock:
            self._clients[client.client_id] = (sid, client)
        self._pool.submit(self._connected, sid, client)

    def _on_viser_disconnect(self, client) -> None:
        with self._lock:
            sid, _ = self._clients.pop(client.client_id, (None, None))
            self._cameras.pop(client.client_id, None)
            scenes = list(self._broadcast)
        for s in scenes:
            s.forget(client.client_id)
        for cb in list(self._disconnect_cbs):
            _guard(cb, sid, client)

    def _on_viser_click(self, event) -> None:
        sid = self.client_session(event.client_id)
        for cb in list(self._click_cbs):
            _guard(cb, sid, event.client_id, tuple(event.ray_origin), tuple(event.ray_direction))

    def _on_viser_rect(self, event) -> None:
        sid = self.client_session(event.client_id)
        with self._lock:
            cam = self._cameras.get(event.client_id)
        try:
            cam = pose_of(event.client.camera)
        except Exception:  # noqa: BLE001 - camera not reported yet
            pass
        for cb in list(self._rect_cbs):
            _guard(cb, sid, event.client_id, tuple(event.screen_min), tuple(event.screen_max), cam)

    def _connected(self, sid: str | None, client: Any) -> None:
        @client.camera.on_update
        def _(cam) -> None:
            pose = pose_of(cam)
            with self._lock:
                self._cameras[client.client_id] = pose
            for cb in list(self._camera_cbs):
                _guard(cb, sid, client.client_id, pose)

        try:
            pose = pose_of(client.camera)
            with self._lock:
                self._cameras[client.client_id] = pose
        except Exception:  # noqa: BLE001
            pass
        with self._lock:
            scenes = list(self._broadcast)
        for s in scenes:
            s.attach(client)
        for cb in list(self._connect_cbs):
            _guard(cb, sid, client)

    # -------------------------------------------------------------- properties
    @property
    def port(self) -> int:
        """The port viser really bound (it moves on if the requested one is busy)."""
        return int(self._server.get_port())

    @property
    def host(self) -> str:
        return self._server.get_host()

    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def client_session(self, client_id: int) -> str | None:
        """The session a connected client belongs to (None: opened without a session)."""
        with self._lock:
            return self._clients.get(client_id, (None, None))[0]

    def clients_of(self, session_id: str) -> list[Any]:
        """The connected clients of one session (a reload or a second tab adds one)."""
        with self._lock:
            return [c for sid, c in self._clients.values() if sid == session_id]

    def all_clients(self) -> list[Any]:
        with self._lock:
            return [c for _, c in self._clients.values()]

    # -------------------------------------------------------------- scenes
    def scene(self, audience: Callable[[], Iterable[Any]] | None = None, *, gap: float = 1.0) -> Scene:
        """A new :class:`Scene`; without ``audience`` it is shown to every client, present and future."""
        s = Scene(audience or self.all_clients, geometry=self.geometry, point_scale=self.point_scale,
                  cameras=self.latest_camera, gap=gap, points=self.points)
        if audience is None:
            with self._lock:
                self._broadcast.append(s)
        return s

    def prepare(self, m: LatentMap, *, shaded: bool = True) -> None:
        """Make what a new tab's first picture of ``m`` needs before any tab asks (e.g. when the map has
        loaded): its geometry, the rows under its ceiling (the default cut), the overview of the default
        budget, its packed points and their light. Shared by every scene (:class:`GeometryCache`), so a
        tab's first scene message is sent at once instead of after ~2 s of numpy on a 2.5M-voxel map."""
        g = self.geometry(m)
        rows, pts = g.below(g.ceiling_z)
        n = m.n if rows is None else len(rows)
        if n > self.points:
            rows, pts = g.overview(g.ceiling_z, _overview_points(self.points))
        g.packed(pts)
        if shaded:
            g.shade_of(rows)

    def prepare_shade(self, m: LatentMap, *, chunk: int = 250_000) -> None:
        """The light of every voxel of ``m``, in chunks (a few tens of MB of temporaries at a time, not the
        hundreds a whole 2.5M-voxel map's would take), for the nodes a query or a refinement adds later."""
        g = self.geometry(m)
        for k in range(0, m.n, chunk):
            g.shade_of(np.arange(k, min(m.n, k + chunk)), background=True)

    # -------------------------------------------------------------- callbacks
    def on_connect(self, func: Callable[[str | None, Any], None]) -> Callable:
        """``func(session_id, client)`` when a client has connected and reported its camera."""
        self._connect_cbs.append(func)
        return func

    def on_disconnect(self, func: Callable[[str | None, Any], None]) -> Callable:
        self._disconnect_cbs.append(func)
        return func

    def on_click(self, func: Callable[[str | None, int, tuple, tuple], None]) -> Callable:
        """``func(session_id, client_id, ray_origin, ray_direction)`` on every plain click."""
        self._click_cbs.append(func)
        return func

    def on_rect_select(self, func: Callable[[str | None, int, tuple, tuple, CameraPose | None], None]) -> Callable:
        """``func(session_id, client_id, screen_min, screen_max, camera)`` on every shift-drag box."""
        self._rect_cbs.append(func)
        return func

    def on_camera(self, func: Callable[[str | None, int, CameraPose], None]) -> Callable:
        """``func(session_id, client_id, pose)`` on every camera update of a client."""
        self._camera_cbs.append(func)
        return func

    # -------------------------------------------------------------- cameras and renders
    def camera_of(self, client_id: int) -> CameraPose | None:
        with self._lock:
            return self._cameras.get(client_id)

    def latest_camera(self, clients: Iterable[Any] | None = None) -> CameraPose | None:
        """The most recently updated camera among ``clients`` (default: every client)."""
        with self._lock:
            ids = list(self._cameras) if clients is None else [c.client_id for c in clients]
            cams = [self._cameras[i] for i in ids if i in self._cameras]
        return max(cams, key=lambda p: p.timestamp) if cams else None

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._server.stop()


def _guard(cb: Callable, *args) -> None:
    """Run a viewer callback; an error is logged, never allowed to take the viewer down."""
    try:
        cb(*args)
    except Exception:  # noqa: BLE001
        log.exception("viewer callback %s failed", getattr(cb, "__name__", cb))
