"""Sessions: one per browser tab, each with its own maps, query, colouring, height cut, selection, camera.

A :class:`Session` holds only what differs per tab: the ids of the maps it shows, its
``QueryParams`` / ``TruthParams``, the results on each shown map (scores, mask, truth: a few
bytes per voxel), its colouring and legend, and its :class:`app.viewer.Scene` (colours (N, 3)
uint8 per shown map; the points are the map's, shared). Maps, encoders and caches come from the
shared :class:`~app.services.maps.MapCatalogue`. One re-entrant lock per session serialises
its requests, viewer callbacks (a thread pool) and background work.

:class:`SessionManager` bounds them (``max_sessions``, least recently used dropped first; idle
ones dropped after ``timeout`` seconds) and keeps the follow links: a follower shows its
presenter's state read-only, in its viewer clients too.
"""

from __future__ import annotations

import dataclasses
import math
import re
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from backend.encoders import embed_texts
from backend.errors import LSMError
from backend.jsonsafe import clean
from backend.latent_map import LatentMap
from backend.query import QueryParams, QueryResult, Truth, TruthParams, get_mode, modes, resolve_truth, run

from app.viewer import SELECTION, CameraPose, Scene, check_budget, rect_select

from .colouring import Colouring, SlotInput, base_colours, colour_slots
from .inspect import instance_rows, pick, select, voxel_info
from .jobs import EventBus
from .maps import MapCatalogue
from .panels import confusion, query_panels
from .projection import row_selection

SID_RE = re.compile(r"^[A-Za-z0-9_-]{8,64}$")
CUT_MODES = ("auto", "none", "height")
WIDE_MASK = 0.5  # a mask covering more than this fraction of a map gets a warning (issue 8 §3)
CAMERA_EVENT_S = 0.5  # at most one camera event per this many seconds


def check_session_id(sid: Any, *, field: str = "X-LSM-Session") -> str:
    if not isinstance(sid, str) or not SID_RE.match(sid):
        raise LSMError("a session id is 8-64 letters, digits, '_' or '-' (the page makes one per tab)", field=field)
    return sid


@dataclass
class SlotResult:
    """The current query's result on one shown map."""

    map_id: str
    result: QueryResult | None = None
    tq: np.ndarray | None = None  # unit text embedding of the query (templates applied)
    truth: Truth | None = None
    metrics: dict | None = None
    timing: dict = field(default_factory=dict)
    _cosine: np.ndarray | None = None

    def cosine(self, m: LatentMap) -> np.ndarray:
        """Cosine similarity of every voxel with the query (threshold-mode scores), computed once."""
        if self._cosine is None:
            self._cosine = m.cosine(self.tq)
        return self._cosine


class Session:
    """The state of one browser tab and the operations the page (and its viewer clients) perform on it."""

    def __init__(self, sid: str, catalogue: MapCatalogue, bus: EventBus, scene: Scene, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.id = check_session_id(sid)
        self.catalogue = catalogue
        self.bus = bus
        self.scene = scene
        self.lock = threading.RLock()
        self._clock = clock
        self.created = self.last_seen = clock()
        self.main_id: str = catalogue.first_id
        self.compare_id: str | None = None
        self.query: QueryParams | None = None
        self.truth = TruthParams()
        self.slots: list[SlotResult] = []
        self.colouring = Colouring()
        self.legend: dict | None = None
        self.cut_mode, self.cut_z = "auto", None
        self.last_pick: dict | None = None
        self.last_selection: dict | None = None
        self.camera: dict | None = None
        self.following: str | None = None
        self._shown: tuple[str, str | None] | None = None
        self._colour_requested = 0  # sequence numbers of colour requests: the latest one wins
        self._colour_applied = 0
        self._seq_lock = threading.Lock()
        self._camera_event = 0.0

    # ------------------------------------------------------------------ housekeeping
    def touch(self) -> None:
        self.last_seen = self._clock()

    def idle_s(self) -> float:
        return self._clock() - self.last_seen

    def label(self) -> str:
        """How the follow picker names this session: query text and main map."""
        name = self.catalogue.info(self.main_id).name
        return f"'{self.query.text}' on {name}" if self.query is not None else f"(no query) {name}"

    def close(self) -> None:
        """Remove everything the session shows from its viewer clients."""
        self.scene.close()

    def _publish(self, kind: str, data: dict) -> None:
        self.bus.publish(kind, data, session=self.id)

    # ------------------------------------------------------------------ view
    def ensure_view(self) -> None:
        """Show the session's maps in its scene if nothing is shown yet (a new tab)."""
        with self.lock:
            if self._shown is None:
                try:
                    self._show(self.main_id, self.compare_id, rerun=True)
                except LSMError:
                    # the map this tab was made with turned out unreadable (found while the catalogue warmed
                    # up): fall back to the first readable one instead of staying stuck on it
                    first = self.catalogue.first_id
                    if first == self.main_id and self.compare_id is None:
                        raise
                    self._show(first, None, rerun=True)

    def show(self, main_id: str, compare_id: str | None = None) -> dict:
        """Show ``main_id`` (and ``compare_id`` beside it); re-run the current query on them."""
        with self.lock:
            out = self._show(main_id, compare_id, rerun=True)
        return out

    def _show(self, main_id: str, compare_id: str | None, *, rerun: bool) -> dict:
        cat = self.catalogue
        cat.info(main_id)
        if compare_id:
            cat.info(compare_id)
            if compare_id == main_id:
                raise LSMError("the compare map must differ from the main map", field="compare_id")
        ids = [main_id] + ([compare_id] if compare_id else [])
        maps = [cat.get(i) for i in ids]
        changed = self._shown != (main_id, compare_id or None)
        self.main_id, self.compare_id = main_id, compare_id or None
        self.last_pick = self.last_selection = None
        self.slots = [SlotResult(i) for i in ids]
        if changed:
            self.scene.show(maps, names=[cat.info(i).name for i in ids], colors=[base_colours(m) for m in maps],
                            cut=self._cut_arg())
            self._shown = (main_id, self.compare_id)
        out: dict[str, Any] = {"main_id": main_id, "compare_id": self.compare_id, "cut": self.cut_state()}
        if self.query is not None and rerun:
            out["query"] = self._run(self.query, self.truth)
        else:
            out["legend"] = self._recolour()
        return out

    def _cut_arg(self):
        return "auto" if self.cut_mode == "auto" else (None if self.cut_mode == "none" else self.cut_z)

    def set_cut(self, mode: str, z: float | None = None) -> dict:
        """Height cut of the 3D view: ``auto`` hides the ceiling, ``none`` shows all, ``height`` cuts at ``z``."""
        if mode not in CUT_MODES:
            raise LSMError(f"unknown cut mode {mode!r}; expected one of {', '.join(CUT_MODES)}", field="mode")
        if mode == "height" and (z is None or not math.isfinite(z)):
            raise LSMError("a height cut needs a finite z (metres)", field="z")
        with self.lock:
            self.ensure_view()
            self.cut_mode, self.cut_z = mode, (float(z) if mode == "height" else None)
            self.scene.set_cut(self.scene.auto_cut() if mode == "auto" else self.cut_z)
            self.last_pick = self.last_selection = None
            return self.cut_state()

    def cut_state(self) -> dict:
        zr = self.scene.z_range()
        return {"mode": self.cut_mode, "z": self.scene.cut, "z_min": zr[0] if zr else None,
                "z_max": zr[1] if zr else None, "auto_z": self.scene.auto_cut()}

    # ------------------------------------------------------------------ queries
    def run(self, params: QueryParams, truth: TruthParams | None = None, *, map_id: str | None = None) -> dict:
        """Run ``params`` on every shown map (ground truth from ``truth``), recolour, return the summary."""
        truth = truth or TruthParams()
        with self.lock:
            if map_id is not None and map_id != self.main_id:
                self._show(map_id, self.compare_id if self.compare_id != map_id else None, rerun=False)
            else:
                self.ensure_view()
            return self._run(params, truth)

    def _run(self, params: QueryParams, truth: TruthParams) -> dict:
        t0 = time.perf_counter()
        cat = self.catalogue
        slots = []
        for s in self.slots:
            ts = time.perf_counter()
            m = cat.get(s.map_id)
            enc = cat.encoder_for(m)
            res = run(m, params, enc, force_encoder=cat.force_encoder, cache=cat.segmentation)
            slot = SlotResult(s.map_id, res, embed_texts(enc, [res.text], params.templates)[0])
            slot.truth = resolve_truth(m, res.text, truth)
            if slot.truth is not None:
                slot.metrics = confusion(res.mask, slot.truth.truth, slot.truth.evaluated)
            slot.timing["query_ms"] = (time.perf_counter() - ts) * 1e3
            slots.append(slot)
        self.query, self.truth, self.slots = params, truth, slots
        self.last_pick = self.last_selection = None
        self.scene.clear_overlays()
        return self._answer(t0, timing={s.map_id: s.timing for s in slots})

    def _answer(self, t0: float, *, timing: dict | None = None) -> dict:
        """Recolour, then the summary with the legend and the time since ``t0``; published as ``query``."""
        legend = self._recolour()
        out = self.summary()
        out["legend"] = legend
        out["timing_ms"] = {"total": (time.perf_counter() - t0) * 1e3, **(timing or {})}
        self._publish("query", out)
        return out

    def set_threshold(self, value: float) -> dict:
        """Move the mode's movable option (threshold: tau; relevancy: cut-off) without new scores."""
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise LSMError("threshold must be a finite number", field="value")
        with self.lock:
            q = self.query
            if q is None:
                raise LSMError("no query yet: run a query first", field="value", status=409)
            mode = get_mode(q.mode)
            if mode.movable is None:
                movable = [d.name for d in modes() if d.movable]
                raise LSMError(f"the {q.mode} mode has no threshold to move ({' and '.join(movable)} modes do)",
                               field="mode", status=409)
            t0 = time.perf_counter()
            try:
                self.query = q.replace(**{mode.movable: float(value)})
            except LSMError as e:
                raise LSMError(str(e), field="value") from None
            for slot in self.slots:
                m = self.catalogue.get(slot.map_id)
                res = slot.result
                mask = mode.remask(res, float(value), m)
                slot.result = dataclasses.replace(res, mask=mask, options={**res.options, mode.movable: float(value)})
                if slot.truth is not None:
                    slot.metrics = confusion(mask, slot.truth.truth, slot.truth.evaluated)
            return self._answer(t0)

    def summary(self) -> dict:
        """The current query and its result on each shown map (what GET /api/query returns)."""
        with self.lock:
            q = self.query
            out: dict[str, Any] = {"main_id": self.main_id, "compare_id": self.compare_id,
                                   "colour_by": self.colouring.colour_by,
                                   "query": {**q.to_dict(), "gt": self.truth.to_dict()} if q else None, "slots": []}
            for slot in self.slots:
                info = self.catalogue.info(slot.map_id)
                d: dict[str, Any] = {"map_id": slot.map_id, "map": info.as_dict(), "n_voxels": info.header.n_voxels}
                res = slot.result
                if res is not None:
                    m = self.catalogue.get(slot.map_id)
                    t = slot.truth
                    d.update(text=res.text, mode=res.mode, n_matches=res.n_matches, score_name=res.score_name,
                             metrics=slot.metrics, timing=slot.timing,
                             gt_labels=[m.label_set.names[i] for i in t.label_ids] if t is not None else None,
                             gt_note=None if t is not None else (
                                 "the map has no ground-truth labels" if m.labels is None else
                                 "ground truth switched off" if self.truth.mode == "none" else
                                 "no ground truth: the query is not a label name (choose labels)"))
                    share = res.n_matches / max(1, m.n)
                    if share > WIDE_MASK:
                        d["warning"] = (f"the mask covers {100 * share:.0f}% of the map: this query matches almost "
                                        f"everything; try segmentation mode or labels + other negatives")
                out["slots"].append(d)
            return clean(out)

    # ------------------------------------------------------------------ colours
    def set_colour(self, colour_by: str, *, score_range: str | None = None,
                   fixed_range: Sequence[float] | None = None) -> dict:
        """Colour by ``colour_by``; of overlapping requests the latest one wins (its ``seq`` is returned)."""
        with self._seq_lock:
            self._colour_requested += 1
            mine = self._colour_requested
        with self.lock:
            new = self.colouring.with_request(colour_by, score_range=score_range, fixed_range=fixed_range)
            if mine < self._colour_applied:  # a later request got here first: it stands
                return dict(self.legend or self._recolour())
            self.colouring, self._colour_applied = new, mine
            legend = self._recolour()
            out = self.summary()
            out["legend"] = legend
            self._publish("query", out)
            return legend

    def set_style(self, *, point_scale: float | None = None, shaded: bool | None = None,
                  background: str | None = "keep", rgb_tint: bool | None = None, points: int | None = None) -> dict:
        """The 3D view's look: point size (x cell size, 0.2-4), shading, background (``#rrggbb``,
        None for the default), RGB-tinted non-matches (a recolour) and the point budget (``points``:
        at most that many voxels drawn per map, an overview beyond it). Returns :meth:`style`."""
        if point_scale is not None and not (math.isfinite(point_scale) and 0.2 <= point_scale <= 4.0):
            raise LSMError("point size must be 0.2 to 4 (times the cell size)", field="point_scale")
        bg: Any = "keep"
        if background != "keep":
            if background is None or background == "":
                bg = None
            elif isinstance(background, str) and re.fullmatch(r"#[0-9A-Fa-f]{6}", background):
                bg = tuple(int(background[i:i + 2], 16) for i in (1, 3, 5))
            else:
                raise LSMError(f"background must be a colour #rrggbb, got {background!r}", field="background")
        if points is not None:
            check_budget(points)
        with self.lock:
            if points is not None:
                self.ensure_view()
                self.scene.set_budget(points)
            self.scene.set_style(point_scale=point_scale, shaded=shaded, background=bg)
            if rgb_tint is not None and bool(rgb_tint) != self.colouring.rgb_tint:
                self.colouring = dataclasses.replace(self.colouring, rgb_tint=bool(rgb_tint))
                self._recolour()
            return self.style()

    def style(self) -> dict:
        """{point_scale, shaded, background, rgb_tint, legend, points} of this session's 3D view
        (``points``: the point budget and how many voxels the view draws of how many)."""
        with self.lock:
            return {**self.scene.style(), "rgb_tint": self.colouring.rgb_tint, "legend": self.legend,
                    "points": self.scene.points_state()}

    def _recolour(self) -> dict:
        """Compute and send the colours of every shown map; returns the legend the page draws."""
        inputs = []
        for slot in self.slots:
            m = self.catalogue.get(slot.map_id)
            if slot.result is None:
                inputs.append(SlotInput(m))
            else:
                inputs.append(SlotInput(m, slot.result.mask, slot.truth, slot.metrics,
                                        cosine=lambda slot=slot, m=m: slot.cosine(m)))
        cols, legend = colour_slots(inputs, self.colouring)
        for k, col in enumerate(cols):
            if k < len(self.scene.clouds):
                self.scene.set_colors(k, col, keep=inputs[k].mask)  # matches stay drawn under the point budget
        self.scene.flush()
        legend["seq"] = self._colour_applied
        legend["points"] = self.scene.points_state()
        self.legend = legend
        return legend

    # ------------------------------------------------------------------ panels
    def panels(self, slot_index: int = 0) -> dict:
        """PR curve (of the cosine score), Otsu, histograms split GT+/GT- of one shown map."""
        with self.lock:
            if not self.slots or self.slots[0].result is None:
                raise LSMError("no query yet: run a query first", status=409)
            if not 0 <= slot_index < len(self.slots):
                raise LSMError(f"slot {slot_index} is not shown (0 = main, 1 = compare)", field="slot")
            slot, q = self.slots[slot_index], self.query
            m = self.catalogue.get(slot.map_id)
            return query_panels(m, slot.cosine(m), map_id=slot.map_id, text=slot.result.text, params=q,
                                truth=slot.truth, metrics=slot.metrics)

    # ------------------------------------------------------------------ voxels, pick, selection
    def voxel(self, map_id: str, row: int, *, highlight: bool = False) -> dict:
        """One voxel's details (and, with ``highlight``, its instance highlighted in the view)."""
        m = self.catalogue.get(map_id)
        try:
            enc = self.catalogue.encoder_for(m, timeout=30)
        except LSMError:
            enc = None
        with self.lock:
            slot = next((s for s in self.slots if s.map_id == map_id), None)
            templates = self.query.templates if self.query else "none"
            emb = self.catalogue.label_embeddings(m, enc, templates) if enc is not None else None
            d = voxel_info(m, row, map_id=map_id, slot=slot, label_embeddings=emb)
            k = next((i for i, s in enumerate(self.slots) if s.map_id == map_id), None)
            if highlight and k is not None:
                self._highlight_instance(d, m, k, row)
        return d

    def _highlight_instance(self, d: dict, m: LatentMap, k: int, row: int) -> None:
        """Draw the picked voxel's instance (``d``: its details, which get ``instance_size``) in slot ``k``."""
        rows = instance_rows(m, row)
        d["instance_size"] = int(len(rows))
        text = f"{d.get('label', 'voxel')} #{d['instance']}" if d["instance"] is not None else None
        self.scene.highlight("pick", k, rows, text=text)
        self.scene.flush()

    def pick_ray(self, origin: Sequence[float], direction: Sequence[float]) -> dict | None:
        """The voxel a click ray hits first across the shown maps, with its instance highlighted."""
        with self.lock:
            self.ensure_view()
            hit = pick(self.scene.clouds, origin, direction)
            if hit is None:
                self.last_pick = None
                self.scene.remove_overlay("pick")
                self._publish("pick", {"hit": False})
                return None
            slot_i, row = hit
            mid = self.slots[slot_i].map_id
            d = self.voxel(mid, row)
            d["instance_size"] = int(len(instance_rows(self.catalogue.get(mid), row)))
            d["hit"] = True
            self.last_pick = d
        # the event first: the page marks the pick (projector, details) before the 3D highlight's
        # frames, which hold a software-WebGL page's main thread ~0.3 s each
        self._publish("pick", d)
        with self.lock:
            if self.last_pick is d:  # not replaced by a newer pick meanwhile
                self._highlight_instance(d, self.catalogue.get(mid), slot_i, row)
        return d

    def select_rect(self, screen_min: Sequence[float], screen_max: Sequence[float], camera: CameraPose) -> dict:
        """Counts and label histogram of the voxels inside a screen rectangle under ``camera``."""
        with self.lock:
            self.ensure_view()
            sel, boxes = select(self.scene.clouds, self.slots, [s.map_id for s in self.slots], camera,
                                        screen_min, screen_max)
            self.last_selection = sel
            self.scene.show_boxes("selection", boxes)
            for c in self.scene.clouds:  # the selected voxels drawn at full resolution (under a point budget)
                if c.n_drawn < len(c.rows):
                    inside = rect_select(c.shown_positions(), camera, screen_min, screen_max)
                    self.scene.set_focus(c.slot, np.asarray(c.rows)[inside])
        self._publish("selection", sel)
        return sel

    def select_rows(self, rows: Sequence[int] | np.ndarray, *, map_id: str | None = None) -> dict:
        """Select voxels by row of one shown map (default the main one; the embedding projector's lasso):
        the summary of a box selection, and the voxels drawn in the selection colour in the 3D view."""
        with self.lock:
            self.ensure_view()
            mid = map_id or self.main_id
            k = next((i for i, s in enumerate(self.slots) if s.map_id == mid), None)
            if k is None:
                raise LSMError(f"map {mid!r} is not shown in this tab", field="map_id", status=409)
            m = self.catalogue.get(mid)
            r = np.unique(np.asarray(rows, np.int64).ravel())
            if len(r) and (r[0] < 0 or r[-1] >= m.n):
                raise LSMError(f"rows must be in 0..{m.n - 1}", field="rows")
            sel = row_selection(m, r, map_ids=[s.map_id for s in self.slots],
                                names=[self.catalogue.info(s.map_id).name for s in self.slots], slot=k,
                                slots=self.slots)
            self.last_selection = sel
        self._publish("selection", sel)  # before the 3D overlay's frames (see pick_ray)
        with self.lock:
            if self.last_selection is sel:
                self.scene.highlight("selection", k, r, color=SELECTION, scale=1.15)
        return sel

    def clear_selection(self) -> None:
        with self.lock:
            self.last_selection = self.last_pick = None
            self.scene.clear_overlays()

    # ------------------------------------------------------------------ camera
    def set_camera(self, preset: str | None = "oblique", *, position=None, look_at=None, up=None) -> dict:
        with self.lock:
            self.ensure_view()
            pose = self.scene.set_camera(preset, position=position, look_at=look_at, up=up)
            self.camera = pose
            return pose

    def camera_reported(self, pose: CameraPose, client_id: int | None = None) -> None:
        """A viewer client of this session moved its camera (viser's thread pool; no session lock)."""
        self.camera = pose.as_dict()
        self.touch()
        self.scene.look(pose, client_id)  # under a point budget: what the camera sees is refined (a worker thread)
        now = time.monotonic()
        if now - self._camera_event >= CAMERA_EVENT_S:
            self._camera_event = now
            self._publish("camera", self.camera)

    def state(self) -> dict:
        """This session's whole state (GET /api/session, without the follow fields)."""
        with self.lock:
            return clean({"id": self.id, "main_id": self.main_id, "compare_id": self.compare_id,
                          "query": self.query.to_dict() if self.query else None, "gt": self.truth.to_dict(),
                          "colour_by": self.colouring.colour_by, "score_range": self.colouring.score_range,
                          "fixed_range": list(self.colouring.fixed_range), "colour_seq": self._colour_applied,
                          "cut": self.cut_state(), "camera": self.camera})


class SessionManager:
    """The live sessions: created on first use, bounded, dropped when idle; the follow links.

    ``make(sid)`` builds a session; ``clients_of(sid)`` lists the viewer clients of a session
    (for moving them between scenes when a follow starts or stops); ``active(sid)`` says whether
    something still holds the session open (viewer clients, event streams): such a session is
    not idle.
    """

    def __init__(self, make: Callable[[str], Session], bus: EventBus, *, timeout: float = 1800.0,
                 max_sessions: int = 64, clients_of: Callable[[str], list] = lambda sid: [],
                 active: Callable[[str], bool] = lambda sid: False) -> None:
        if not timeout > 0:
            raise LSMError("the session timeout must be positive (seconds)", field="--session-timeout")
        if int(max_sessions) < 1:
            raise LSMError("at least one session must be allowed", field="--max-sessions")
        self.timeout = float(timeout)
        self.max_sessions = int(max_sessions)
        self._make = make
        self._bus = bus
        self._clients_of = clients_of
        self._active = active
        self._lock = threading.Lock()
        self._sessions: OrderedDict[str, Session] = OrderedDict()
        self._last_sweep = 0.0
        bus.presenter_of = self.presenter_of

    # ------------------------------------------------------------------ lookup
    def get(self, sid: str) -> Session:
        """The session ``sid``, created with the defaults when it does not exist (never another's state)."""
        check_session_id(sid)
        self.sweep(every=1.0)
        evicted = []
        with self._lock:
            s = self._sessions.get(sid)
            if s is None:
                s = self._sessions[sid] = self._make(sid)
                while len(self._sessions) > self.max_sessions:
                    evicted.append(self._sessions.popitem(last=False)[1])
            self._sessions.move_to_end(sid)
        s.touch()
        for v in evicted:
            self._closed(v)
        return s

    def peek(self, sid: str | None) -> Session | None:
        """The session ``sid`` if it exists (no creation, no touch)."""
        with self._lock:
            return self._sessions.get(sid) if sid else None

    def __len__(self) -> int:
        with self._lock:
            return len(self._sessions)

    def ids(self) -> list[str]:
        with self._lock:
            return list(self._sessions)

    def shown(self, s: Session) -> Session:
        """The session whose state ``s`` shows: its presenter while it follows one, else itself."""
        p = self.peek(s.following) if s.following else None
        return p if p is not None else s

    def presenter_of(self, sid: str) -> str | None:
        s = self.peek(sid)
        return s.following if s is not None else None

    def followers(self, sid: str) -> list[str]:
        with self._lock:
            return [k for k, s in self._sessions.items() if s.following == sid]

    def audience(self, sid: str) -> list:
        """The viewer clients showing session ``sid``'s scene: its own and its followers' (none while it follows)."""
        s = self.peek(sid)
        if s is None or s.following:
            return []
        out = list(self._clients_of(sid))
        for f in self.followers(sid):
            out.extend(self._clients_of(f))
        return out

    # ------------------------------------------------------------------ lifetime
    def sweep(self, *, every: float = 0.0) -> list[str]:
        """Drop sessions idle for longer than the timeout; returns their ids."""
        now = time.monotonic()
        if now - self._last_sweep < every:
            return []
        self._last_sweep = now
        with self._lock:
            candidates = list(self._sessions.values())
        for s in candidates:
            if self._active(s.id):
                s.touch()
        gone = []
        with self._lock:
            for sid, s in list(self._sessions.items()):
                if s.idle_s() > self.timeout:
                    gone.append(self._sessions.pop(sid))
        for s in gone:
            self._closed(s)
        return [s.id for s in gone]

    def drop(self, sid: str) -> bool:
        with self._lock:
            s = self._sessions.pop(sid, None)
        if s is not None:
            self._closed(s)
        return s is not None

    def close_all(self) -> None:
        with self._lock:
            gone = list(self._sessions.values())
            self._sessions.clear()
        for s in gone:
            s.close()

    def _closed(self, s: Session) -> None:
        """After ``s`` left the table: its followers stand on their own again, its nodes go."""
        for f in [x for x in (self.peek(k) for k in self.ids()) if x is not None and x.following == s.id]:
            self._set_following(f, None, old=s)
        if s.following:
            p = self.peek(s.following)
            for c in self._clients_of(s.id):
                if p is not None:
                    p.scene.detach(c)
        s.close()

    # ------------------------------------------------------------------ follow
    def follow(self, sid: str, presenter: str | None) -> dict:
        """Make session ``sid`` follow ``presenter`` (read-only mirror), or stand alone again (None)."""
        s = self.get(sid)
        if presenter is None:
            if s.following:
                self._set_following(s, None)
            return self.state(s)
        check_session_id(presenter, field="presenter")
        if presenter == sid:
            raise LSMError("a tab cannot follow itself", field="presenter")
        p = self.peek(presenter)
        if p is None:
            raise LSMError(f"no session {presenter!r} (GET /api/sessions lists them)", field="presenter", status=404)
        root = p.following or p.id  # followers always point at a presenter that follows nobody
        if root == sid:
            raise LSMError(f"session {presenter} follows this tab; it cannot be followed back", field="presenter")
        rp = self.peek(root) or p
        rp.ensure_view()
        for f in [self.peek(k) for k in self.followers(sid)]:
            if f is not None:
                self._set_following(f, rp)
        self._set_following(s, rp)
        return self.state(s)

    def _set_following(self, s: Session, presenter: Session | None, *, old: Session | None = None) -> None:
        """Move ``s``'s viewer clients from the scene they show to ``presenter``'s (or ``s``'s own)."""
        old = old or self.peek(s.following) or s
        clients = list(self._clients_of(s.id))
        with s.lock:
            s.following = presenter.id if presenter is not None else None
        target = presenter or s
        if target is s:
            s.ensure_view()
        for c in clients:
            old.scene.detach(c)
            target.scene.attach(c)
        if presenter is not None and presenter.camera is not None and clients:
            target.scene.mirror_camera(presenter.camera, clients)
        self._bus.publish("follow", {"following": s.following,
                                     "label": presenter.label() if presenter is not None else None},
                          session=s.id)
        for p in {old, target} - {s}:
            self._bus.publish("follow", {"followers": len(self.followers(p.id))}, session=p.id)

    def read_only(self, s: Session) -> None:
        """Raise the 409 of a mutating request from a following tab."""
        if s.following:
            raise LSMError(f"this tab follows session {s.following} (read-only); stop following to change it",
                           field="follow", status=409)

    # ------------------------------------------------------------------ views for the API
    def state(self, s: Session) -> dict:
        """GET /api/session: the shown state (the presenter's while following) with this tab's follow fields."""
        shown = self.shown(s)
        out = shown.state()
        out.update(id=s.id, following=s.following, followers=len(self.followers(s.id)),
                   viewer_clients=len(self._clients_of(s.id)))
        return out

    def listing(self) -> dict:
        """GET /api/sessions: every live session with a label, its viewer clients and idle time."""
        rows = []
        for sid in self.ids():
            s = self.peek(sid)
            if s is None:
                continue
            rows.append({"id": sid, "label": s.label(), "viewer_clients": len(self._clients_of(sid)),
                         "idle_s": round(s.idle_s(), 1), "following": s.following})
        return {"sessions": rows}
