"""Background jobs and the events the page receives about them (server-sent, thread-safe).

:class:`EventBus` fans small JSON events out to the open pages. An event is *global* (encoder
status, the shared eval run) or belongs to one *session* (its query summary, pick, selection,
camera, per-class table, follow changes). A subscriber is one page's event stream: it gets the
global events and those of its own session and, while its session follows a presenter, the
presenter's ``FORWARDED`` ones (what it shows; the presenter's own ``follow`` events are about
the presenter and stay with it). The bus asks ``presenter_of`` at publish time, so a follow
takes effect at once for open streams.

:class:`Job` runs a function in a thread and reports its progress as ``job`` events.
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any, Callable

from backend.errors import LSMError
from backend.jsonsafe import clean

REPLAYED = ("status", "job")  # global events a new stream gets at once (the latest of each kind)
FORWARDED = ("query", "camera", "pick", "selection", "job")  # a presenter's events its followers' streams get


class Subscription:
    """One event stream: a queue on the stream's event loop, fed from any thread."""

    def __init__(self, session: str | None, *, maxsize: int = 256) -> None:
        self.session = session
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=maxsize)
        self.loop = asyncio.get_running_loop()

    def put(self, ev: dict) -> None:
        try:
            self.loop.call_soon_threadsafe(_put, self.queue, ev)
        except RuntimeError:  # loop closed
            pass


def _put(q: asyncio.Queue, ev: dict) -> None:
    if q.full():  # a slow reader loses the oldest events, never blocks a publisher
        try:
            q.get_nowait()
        except asyncio.QueueEmpty:
            pass
    q.put_nowait(ev)


class EventBus:
    """Publish ``(kind, data)`` to the global channel or to one session's channel."""

    def __init__(self, *, presenter_of: Callable[[str], str | None] = lambda sid: None) -> None:
        self.presenter_of = presenter_of
        self._subs: list[Subscription] = []
        self._lock = threading.Lock()
        self.seq = 0
        self.last: dict[str, dict] = {}  # latest global event of each kind

    def subscribe(self, session: str | None = None) -> Subscription:
        """A new stream (call on the stream's event loop) for ``session`` (None: global events only)."""
        sub = Subscription(session)
        with self._lock:
            self._subs.append(sub)
            replay = [self.last[k] for k in REPLAYED if k in self.last]
        for ev in replay:
            sub.put(ev)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            self._subs = [s for s in self._subs if s is not sub]

    def n_streams(self, session: str) -> int:
        with self._lock:
            return sum(1 for s in self._subs if s.session == session)

    def publish(self, kind: str, data: dict, *, session: str | None = None) -> dict:
        """Send an event; ``session`` None is global. Returns the event."""
        with self._lock:
            self.seq += 1
            ev = {"type": kind, "seq": self.seq, "session": session, "data": clean(data)}
            if session is None:
                self.last[kind] = ev
            subs = list(self._subs)
        for sub in subs:
            if session is None or sub.session == session or (
                    kind in FORWARDED and sub.session is not None and self.presenter_of(sub.session) == session):
                sub.put(ev)
        return ev


class Job:
    """A background computation with a progress fraction, reported as ``job`` events.

    ``func(progress)`` runs in a daemon thread; ``progress(fraction, message)`` updates the
    job. The events go to the sessions in ``sessions`` (a set that may grow: a second session
    asking for the same per-class table joins it) or, when it is None, to everybody.
    """

    def __init__(self, name: str, func: Callable[[Callable[[float, str], None]], Any], bus: EventBus, *,
                 sessions: set[str] | None = None, key: Any = None) -> None:
        self.name = name
        self.key = key
        self.status = "running"
        self.progress = 0.0
        self.message = "starting"
        self.result: Any = None
        self.error: str | None = None
        self.started = time.time()
        self.finished: float | None = None
        self.sessions = sessions
        self._bus = bus
        self._func = func
        self._thread = threading.Thread(target=self._run, name=f"lsm-job-{name}", daemon=True)
        self._thread.start()

    def notify(self, session: str) -> None:
        """Send this job's events to ``session`` too."""
        if self.sessions is not None:
            self.sessions.add(session)

    def _publish(self) -> None:
        d = self.as_dict()
        if self.sessions is None:
            self._bus.publish("job", d)
        else:
            for sid in list(self.sessions):
                self._bus.publish("job", d, session=sid)

    def _progress(self, fraction: float, message: str = "") -> None:
        self.progress = float(max(0.0, min(1.0, fraction)))
        self.message = message
        self._publish()

    def _run(self) -> None:
        try:
            self.result = self._func(self._progress)
            self.status, self.progress, self.message = "done", 1.0, "done"
        except LSMError as e:
            self.status, self.error = "error", str(e)
        except Exception as e:  # noqa: BLE001 - reported to the page, never crashes the server
            self.status, self.error = "error", f"{e.__class__.__name__}: {e}"
        self.finished = time.time()
        self._publish()

    def wait(self, timeout: float | None = None) -> bool:
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def as_dict(self) -> dict:
        return {"name": self.name, "status": self.status, "progress": self.progress, "message": self.message,
                "error": self.error, "elapsed_s": (self.finished or time.time()) - self.started}
