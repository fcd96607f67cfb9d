"""``Services``: everything the dashboard's routes use, wired together (no web code).

One :class:`~app.services.maps.MapCatalogue` (maps, encoders, caches), one
:class:`~app.services.jobs.EventBus`, the :class:`~app.services.session.SessionManager`, the
shared eval result and per-class tables, and optionally the viewer (``app.viewer.Viewer``):
its clients are tied to the session in their websocket path, their clicks, box selections and
cameras land in that session, and a presenter's camera is copied to its followers' clients.
Without a viewer every session still has a (headless) scene, so everything but rendering and
browser cameras works: that is how the unit tests run.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Sequence

from backend.errors import LSMError
from backend.jsonsafe import clean
from backend.query import QueryParams

from app.viewer import CameraPose, GeometryCache, Scene, Viewer, background_thread

from .eval_panels import EvalPanels
from .jobs import EventBus, Job
from .maps import MapCatalogue
from .panels import class_table
from .projection import Projections
from .session import Session, SessionManager

MIRROR_S = 0.1  # a presenter's camera reaches its followers at most this long after it moved
VIEW_WARM_S = 60.0  # the queries' warm-up waits at most this long for the first map's 3D view


class Services:
    """The dashboard's state and operations, shared by every route and viewer callback."""

    def __init__(self, paths: Sequence[str | Path], *, encoder_id: str | None = None, force_encoder: bool = False,
                 eval_dir: str | Path | None = None, export_dir: str | Path | None = None, max_loaded: int = 4,
                 viewer: Viewer | None = None, eval_options: dict | None = None, session_timeout: float = 1800.0,
                 max_sessions: int = 64) -> None:
        self.started = time.time()
        self.bus = EventBus()
        self.viewer = viewer
        self.geometry = viewer.geometry if viewer is not None else GeometryCache()
        self.sessions = SessionManager(self._make_session, self.bus, timeout=session_timeout,
                                       max_sessions=max_sessions, clients_of=self.clients_of, active=self._active)
        self.catalogue = MapCatalogue(paths, encoder_id=encoder_id, force_encoder=force_encoder,
                                      max_loaded=max_loaded, on_change=self._status_changed)
        self.export_dir = Path(export_dir) if export_dir else Path.cwd() / "exports"
        self.eval = EvalPanels(self.catalogue, self.bus, eval_dir=eval_dir, options=eval_options)
        self.projections = Projections(self.catalogue)  # the projector's cache, shared by every tab
        self._class_jobs: OrderedDict[tuple, Job] = OrderedDict()
        self._lock = threading.Lock()
        self._relays: dict[str, _CameraRelay] = {}
        self._view_ready = threading.Event()  # the first map's 3D view is prepared (or failed)
        self._stop = threading.Event()
        self._janitor: threading.Thread | None = None
        if viewer is not None:
            viewer.on_connect(self._on_connect)
            viewer.on_disconnect(self._on_disconnect)
            viewer.on_click(self._on_click)
            viewer.on_rect_select(self._on_rect)
            viewer.on_camera(self._on_camera)

    # ------------------------------------------------------------------ sessions
    def _make_session(self, sid: str) -> Session:
        audience = (lambda: self.sessions.audience(sid))
        if self.viewer is not None:
            scene = self.viewer.scene(audience)
        else:
            scene = Scene(audience, geometry=self.geometry)
        return Session(sid, self.catalogue, self.bus, scene)

    def clients_of(self, sid: str) -> list:
        return self.viewer.clients_of(sid) if self.viewer is not None else []

    def _active(self, sid: str) -> bool:
        return bool(self.clients_of(sid)) or self.bus.n_streams(sid) > 0

    def session(self, sid: str) -> Session:
        """The session of ``sid`` (created with the defaults when new), with its maps shown."""
        s = self.sessions.get(sid)
        s.ensure_view()
        return s

    # ------------------------------------------------------------------ start-up, status, shutdown
    def start_background(self) -> None:
        """Load the encoders and the first map without blocking start-up; start the session janitor."""
        self.catalogue.start_encoders()
        threading.Thread(target=self._warm, daemon=True, name="lsm-warm").start()
        if self.viewer is not None:
            threading.Thread(target=self._prepare_view, daemon=True, name="lsm-view-warm").start()
        else:
            self._view_ready.set()
        if self._janitor is None:
            self._janitor = threading.Thread(target=self._sweep_loop, daemon=True, name="lsm-sessions")
            self._janitor.start()

    def _warm(self) -> None:
        """Read the first map, then warm what its first queries need (label embeddings, the segmentation
        prediction: seconds of CPU on a large map) once the first map's 3D view is ready (a tab's first
        picture waits for that). Not at a lower priority: the thread pools of the products it is the first
        to use (backend/products.py) are made by it, and threads inherit their maker's priority."""
        try:
            self.catalogue.get(self.catalogue.first_id)
        except Exception:  # noqa: BLE001 - catalogue.warm reports it and moves on to the next map
            pass
        self._view_ready.wait(VIEW_WARM_S)
        self.catalogue.warm()

    def _prepare_view(self) -> None:
        """The first map's 3D view made ready as soon as the map is read (the warm-up reads it; this waits
        for that read): the first picture of a new tab then waits for no numpy (Viewer.prepare)."""
        try:
            m = self.catalogue.get(self.catalogue.first_id)
            self.viewer.prepare(m)
        except Exception:  # noqa: BLE001 - a map that cannot be read is reported by the warm-up
            return
        finally:
            self._view_ready.set()
        background_thread()  # then the light of every voxel, so that a query's new points (matches beyond
        self.viewer.prepare_shade(m)  # the overview, a new overview) do not wait for theirs

    def _sweep_loop(self) -> None:
        period = max(0.05, min(30.0, self.sessions.timeout / 3))
        while not self._stop.wait(period):
            self.sessions.sweep()

    def _status_changed(self) -> None:
        self.bus.publish("status", self.status())

    def status(self) -> dict:
        return {**self.catalogue.status(), "viewer_clients": self.viewer.n_clients if self.viewer else 0,
                "viewer_port": self.viewer.port if self.viewer else None, "sessions": len(self.sessions),
                "uptime_s": time.time() - self.started}

    def close(self) -> None:
        self._stop.set()
        self.eval.close()
        self.sessions.close_all()
        if self.viewer is not None:
            self.viewer.stop()

    # ------------------------------------------------------------------ per-class tables (shared)
    def classes(self, s: Session, *, start: bool = True) -> dict:
        """Per-class queryability of ``s``'s main map under its mode and options (a shared background job)."""
        with s.lock:
            q = s.query or QueryParams()
            truth, map_id = s.truth, s.main_id
        key = (map_id, truth.include_void) + q.options_key()
        with self._lock:
            job = self._class_jobs.get(key)
            if job is None and start:
                job = Job("classes", lambda progress: self._class_table(map_id, q, truth, progress), self.bus,
                          sessions={s.id}, key=key)
                self._class_jobs[key] = job
                while len(self._class_jobs) > 16:
                    self._class_jobs.popitem(last=False)
            elif job is not None:
                job.notify(s.id)
        if job is None:
            return {"status": "idle"}
        out = {**job.as_dict(), "map_id": map_id, "mode": q.mode}
        if job.status == "done":
            out["rows"] = job.result
        return clean(out)

    def _class_table(self, map_id: str, q, truth, progress) -> list[dict]:
        m = self.catalogue.get(map_id)
        enc = self.catalogue.encoder_for(m)
        return class_table(m, enc, q, truth, cache=self.catalogue.segmentation,
                           force_encoder=self.catalogue.force_encoder, progress=progress)

    # ------------------------------------------------------------------ viewer
    def require_viewer(self) -> Viewer:
        if self.viewer is None:
            raise LSMError("no viewer is running", status=409)
        return self.viewer

    def browser_camera(self, s: Session) -> CameraPose | None:
        """The latest camera of the viewer clients showing ``s`` (its own, else its presenter's)."""
        v = self.require_viewer()
        return v.latest_camera(self.clients_of(s.id)) or v.latest_camera(self.sessions.audience(s.id))

    def _on_connect(self, sid: str | None, client: Any) -> None:
        if sid is None:
            return  # the plain /viewer/: no session, nothing shown
        s = self.sessions.get(sid)
        s.ensure_view()
        shown = self.sessions.shown(s)
        shown.scene.attach(client)
        if shown is not s and shown.camera is not None:
            shown.scene.mirror_camera(shown.camera, [client])

    def _on_disconnect(self, sid: str | None, client: Any) -> None:
        s = self.sessions.peek(sid)
        if s is None:
            return
        s.scene.forget(client.client_id)
        shown = self.sessions.shown(s)
        if shown is not s:
            shown.scene.forget(client.client_id)

    def _mutable(self, sid: str | None) -> Session | None:
        s = self.sessions.peek(sid)
        return None if s is None or s.following else s

    def _on_click(self, sid: str | None, client_id: int, origin: tuple, direction: tuple) -> None:
        s = self._mutable(sid)
        if s is None:
            return
        try:
            s.pick_ray(origin, direction)
        except Exception as e:  # noqa: BLE001 - a callback must never take the viewer down
            self.bus.publish("error", {"where": "pick", "error": str(e)}, session=s.id)

    def _on_rect(self, sid: str | None, client_id: int, smin: tuple, smax: tuple, cam: CameraPose | None) -> None:
        s = self._mutable(sid)
        if s is None or cam is None:
            return
        try:
            s.select_rect(smin, smax, cam)
        except Exception as e:  # noqa: BLE001
            self.bus.publish("error", {"where": "selection", "error": str(e)}, session=s.id)

    def _on_camera(self, sid: str | None, client_id: int, pose: CameraPose) -> None:
        s = self._mutable(sid)
        if s is None:
            return
        s.camera_reported(pose, client_id)
        followers = self.sessions.followers(s.id)
        if followers:
            with self._lock:
                relay = self._relays.get(s.id)
                if relay is None:
                    relay = self._relays[s.id] = _CameraRelay(self, s.id)
            relay.moved(pose.as_dict())


class _CameraRelay:
    """Copies a presenter's camera to its followers' viewer clients, at most every MIRROR_S seconds
    (the last pose of a burst is always sent)."""

    def __init__(self, services: Services, sid: str) -> None:
        self._services = services
        self._sid = sid
        self._lock = threading.Lock()
        self._pending: dict | None = None
        self._last = 0.0
        self._timer: threading.Timer | None = None

    def moved(self, pose: dict) -> None:
        with self._lock:
            self._pending = pose
            wait = self._last + MIRROR_S - time.monotonic()
            if wait > 0:
                if self._timer is None:
                    self._timer = threading.Timer(wait, self._send)
                    self._timer.daemon = True
                    self._timer.start()
                return
        self._send()

    def _send(self) -> None:
        with self._lock:
            pose, self._pending, self._timer = self._pending, None, None
            self._last = time.monotonic()
        if pose is None:
            return
        sv = self._services
        s = sv.sessions.peek(self._sid)
        if s is None:
            return
        clients = [c for f in sv.sessions.followers(self._sid) for c in sv.clients_of(f)]
        if clients:
            s.scene.mirror_camera(pose, clients)
