"""Run the dashboard (uvicorn + viser) in-process: used by `lsm serve`, the tests and the benchmark."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path
from typing import Sequence

import uvicorn

from backend.errors import LSMError

from app.services import Services
from app.viewer import Viewer, check_budget

from .main import create_app
from .security import MAX_BODY, TOKEN_RE, WILDCARD, DeadlineH11Protocol, is_loopback, new_token

WS_MAX_SIZE = 8 * 1024 * 1024  # what a browser may send in one websocket message (camera, clicks: small; the 3D PNG is drawn on the server)


def port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class Dashboard:
    """The whole dashboard: Services + viser Viewer + uvicorn serving the FastAPI app.

    ``Dashboard(maps).start()`` runs uvicorn in a background thread (tests, benchmark);
    ``Dashboard(maps).serve()`` runs it in the calling thread until Ctrl-C (`lsm serve`).
    """

    def __init__(self, maps: Sequence[str | Path], *, host: str = "127.0.0.1", port: int = 8000,
                 encoder: str | None = None, force_encoder: bool = False, eval_dir: str | Path | None = None,
                 export_dir: str | Path | None = None, log_level: str = "warning", viewer_port: int = 0,
                 eval_options: dict | None = None, session_timeout: float = 1800.0, max_sessions: int = 64,
                 token: str | None = None, allow_hosts: Sequence[str] = (), max_body: int = MAX_BODY,
                 points: int | None = None) -> None:
        """``token``: required of every request (None: none on a loopback ``host``, a generated one,
        kept in :func:`app.server.security.token_file`, on any other); ``allow_hosts``: extra names the
        Host header may carry; ``max_body``: the largest request body accepted (bytes); ``points``: the
        3D view's point budget every new tab starts with (None: the default, 500k)."""
        if token is not None and not TOKEN_RE.fullmatch(token):
            raise LSMError("the token must have at least 8 characters, all letters, digits or . _ ~ + / = -",
                           field="--token")
        self.token_path: Path | None = None
        if token is None and not is_loopback(host):
            token, self.token_path = new_token()
        self.token = token
        if port and not port_free(host, port):
            raise LSMError(f"port {port} on {host} is already in use; pass --port with a free port", field="--port")
        self.host, self.port = host, (port or free_port(host))
        points = check_budget(points) if points is not None else None
        self.viewer = Viewer(host="127.0.0.1", port=viewer_port)  # loopback only: reached through the proxy
        if points is not None:
            self.viewer.points = points
        try:
            self.services = Services(maps, encoder_id=encoder, force_encoder=force_encoder, eval_dir=eval_dir,
                                     export_dir=export_dir, eval_options=eval_options, viewer=self.viewer,
                                     session_timeout=session_timeout, max_sessions=max_sessions)
        except BaseException:
            self.viewer.stop()
            raise
        self.services.catalogue.start_encoders()  # the slowest part of start-up: begin at once, in the background
        hosts = list(allow_hosts) + ([socket.gethostname()] if host in WILDCARD else [])
        self.app = create_app(self.services, bind=host, port=self.port, allow_hosts=hosts, token=token,
                              max_body=max_body)
        # no access log with a token: the first request of a browser carries it in its query string
        config = uvicorn.Config(self.app, host=self.host, port=self.port, log_level=log_level, ws_max_size=WS_MAX_SIZE,
                                ws_ping_interval=None, timeout_graceful_shutdown=2, lifespan="on",
                                access_log=token is None, http=DeadlineH11Protocol, timeout_keep_alive=5,
                                h11_max_incomplete_event_size=16 * 1024)
        self.server = uvicorn.Server(config)
        # long-lived responses (the page's event stream) end as soon as uvicorn starts shutting down
        self.app.state.closing = lambda: bool(self.server.should_exit)
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = socket.gethostname() if self.host in WILDCARD else self.host
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}/"

    @property
    def login_url(self) -> str:
        """The URL to open in a browser: :attr:`url` with the token once (the server then sets a cookie)."""
        return self.url + (f"?token={self.token}" if self.token else "")

    def start(self, *, timeout: float = 30.0) -> "Dashboard":
        self.services.start_background()
        self._thread = threading.Thread(target=self.server.run, name="lsm-uvicorn", daemon=True)
        self._thread.start()
        t0 = time.time()
        while not self.server.started:
            if not self._thread.is_alive():
                raise LSMError(f"the web server did not start on {self.host}:{self.port}")
            if time.time() - t0 > timeout:
                raise LSMError("the web server did not start in time")
            time.sleep(0.02)
        return self

    def wait(self) -> None:
        """Block until the server started with :meth:`start` stops (Ctrl-C stops it)."""
        try:
            while self._thread is not None and self._thread.is_alive():
                self._thread.join(0.5)
        except KeyboardInterrupt:
            pass

    def serve(self) -> None:
        """Run until Ctrl-C, then stop uvicorn and viser and free both ports."""
        self.services.start_background()
        try:
            self.server.run()
        finally:
            self.close()

    def stop(self) -> None:
        self.server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=10)
        self.close()

    def close(self) -> None:
        self.services.close()

    def __enter__(self) -> "Dashboard":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
