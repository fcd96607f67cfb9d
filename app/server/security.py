"""Access control of the dashboard (issue 12 §4, the Jupyter model), as one ASGI middleware.

Every request and websocket upgrade, before any route runs:

1. **Host allow-list** (closes DNS rebinding): the ``Host`` header must name localhost, 127.0.0.1,
   [::1], the bound address or a name given with ``--allow-host``; on a wildcard bind (0.0.0.0, ::)
   any IP literal is accepted too (a rebinding attack needs a name). Otherwise 400 with a JSON error.
2. **Origin** (closes cross-site requests and sockets): a request or websocket upgrade whose
   ``Origin`` header is present and is not this server's own origin is refused (403). Clients that
   send no Origin (curl, scripts, the tests) are not browsers running someone else's page.
3. **Token**, when the server has one: the ``?token=`` query parameter once (answered with an
   HttpOnly, SameSite=Strict cookie; a page URL is redirected to itself without the token), then the
   cookie; scripts may send ``Authorization: token <T>`` (or ``Bearer``). Compared with
   :func:`hmac.compare_digest`; never logged (the server runs without access log when it has one).
4. **Body cap**: a request body larger than ``max_body`` is refused with 413 before the route reads it;
   a body that stops arriving for ``BODY_TIMEOUT`` seconds is answered 408.

:class:`DeadlineH11Protocol` (uvicorn's h11 protocol) closes a connection whose request head is not
complete ``HEAD_TIMEOUT`` seconds after it opened or after its previous response (slow or half-sent
requests held connections for ever).

The routes' own rule that no GET has a side effect lives in the routers (e.g. ``POST /api/eval``).
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import os
import re
import secrets
from pathlib import Path
from typing import Iterable
from urllib.parse import parse_qsl, quote, urlencode, urlsplit

from uvicorn.protocols.http.h11_impl import H11Protocol

from backend.userdirs import private_dir, user_cache_dir

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
WILDCARD = ("0.0.0.0", "::", "")
TOKEN_RE = re.compile(r"[A-Za-z0-9._~+/=-]{8,256}")  # safe in a URL query and a cookie value
MAX_BODY = 1024 * 1024  # JSON API bodies are small (a query, a selection): 1 MiB is generous
TOKEN_PARAM = "token"
BODY_METHODS = {"POST", "PUT", "PATCH", "DELETE"}
HEAD_TIMEOUT = 10.0  # seconds for a request line and headers to arrive
BODY_TIMEOUT = 10.0  # seconds of silence allowed while a request body arrives


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` exposes the server to this machine only."""
    h = host.strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def host_name(header: str) -> str:
    """The host part of a ``Host`` header value (``[::1]:8000`` -> ``::1``, ``Example:80`` -> ``example``)."""
    h = header.strip().lower()
    if h.startswith("["):
        return h[1:h.find("]")] if "]" in h else h
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


def allowed_hosts(bind: str, extra: Iterable[str] = ()) -> frozenset[str]:
    """The host names a request may name: loopback names, the bound address, ``--allow-host`` names."""
    names = set(LOOPBACK_NAMES) | {host_name(h) for h in extra if h}
    if bind not in WILDCARD:
        names.add(host_name(bind) if not bind.count(":") > 1 else bind.strip("[]").lower())
    return frozenset(names)


def token_file() -> Path:
    """Where a generated token is kept: ``$XDG_CACHE_HOME/lsm-inspector/token`` (default ~/.cache)."""
    return user_cache_dir("token")


def new_token(path: Path | None = None) -> tuple[str, Path]:
    """A fresh random token, written to ``path`` (default :func:`token_file`) readable by the user only (0600)."""
    path = Path(path or token_file())
    private_dir(path.parent, create=True, field="token")  # a folder only this user can write (or LSMError)
    token = secrets.token_urlsafe(32)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (token + "\n").encode())
    finally:
        os.close(fd)
    os.replace(tmp, path)
    return token, path


def _json(status: int, message: str, field: str | None, extra_headers: list | None = None) -> tuple[dict, dict]:
    body = json.dumps({"error": message, "field": field}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    headers += extra_headers or []
    return ({"type": "http.response.start", "status": status, "headers": headers},
            {"type": "http.response.body", "body": body})


class Guard:
    """ASGI middleware applying the module's four checks to every HTTP request and websocket upgrade."""

    def __init__(self, app, *, bind: str, port: int, allow_hosts: Iterable[str] = (), token: str | None = None,
                 max_body: int = MAX_BODY) -> None:
        self.app = app
        self.wildcard = bind in WILDCARD
        self.hosts = allowed_hosts(bind, allow_hosts)
        self.token = token.encode() if token else None
        self.cookie = f"lsm-token-{port}"  # cookies ignore ports: one per server on this host
        self.max_body = int(max_body)

    # ------------------------------------------------------------------ checks
    def _host_ok(self, host: str) -> bool:
        name = host_name(host)
        return bool(name) and (name in self.hosts or (self.wildcard and _is_ip(name)))

    def _token_ok(self, candidate: str | None) -> bool:
        return candidate is not None and self.token is not None and \
            hmac.compare_digest(candidate.encode("utf-8", "replace"), self.token)

    def _presented(self, headers: dict, query: list) -> tuple[bool, bool]:
        """(authorised, via the query parameter)."""
        for k, v in query:
            if k == TOKEN_PARAM and self._token_ok(v):
                return True, True
        auth = headers.get("authorization", "")
        scheme, _, value = auth.partition(" ")
        if scheme.lower() in ("token", "bearer") and self._token_ok(value.strip()):
            return True, False
        for part in headers.get("cookie", "").split(";"):
            k, _, v = part.strip().partition("=")
            if k == self.cookie and self._token_ok(v):
                return True, False
        return False, False

    # ------------------------------------------------------------------ ASGI
    async def __call__(self, scope, receive, send) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = headers.get("host", "")

        async def refuse(status: int, message: str, field: str | None, extra: list | None = None) -> None:
            if kind == "websocket":  # before accept: uvicorn answers the upgrade with 403
                await send({"type": "websocket.close", "code": 1008})
                return
            start, body = _json(status, message, field, extra)
            await send(start)
            await send(body)

        if not self._host_ok(host):
            await refuse(400, f"Host {host_name(host)!r} is not served here: use localhost or the address the server "
                              "listens on, or start it with --allow-host NAME", "Host")
            return
        origin = headers.get("origin")
        if origin is not None and urlsplit(origin).netloc.lower() != host.strip().lower():
            await refuse(403, "cross-origin request refused: the dashboard only answers its own page", "Origin")
            return
        query = parse_qsl(scope.get("query_string", b"").decode("latin-1"), keep_blank_values=True)
        set_cookie: list = []
        if self.token is not None:
            ok, via_query = self._presented(headers, query)
            if not ok:
                await refuse(401, "this dashboard needs its token: open the URL `lsm serve` printed "
                                  "(…/?token=…) or send the header 'Authorization: token <T>'", "token")
                return
            if via_query:
                cookie = f"{self.cookie}={self.token.decode()}; Path=/; HttpOnly; SameSite=Strict"
                set_cookie = [(b"set-cookie", cookie.encode("latin-1"))]
                path = scope.get("path", "/")
                if kind == "http" and scope.get("method") == "GET" and not path.startswith("/api/"):
                    rest = urlencode([(k, v) for k, v in query if k != TOKEN_PARAM])
                    location = quote(scope.get("root_path", "") + path) + (f"?{rest}" if rest else "")
                    await send({"type": "http.response.start", "status": 303,
                                "headers": [(b"location", location.encode("latin-1")), (b"content-length", b"0"),
                                            (b"cache-control", b"no-store")] + set_cookie})
                    await send({"type": "http.response.body", "body": b""})
                    return
        if kind == "http" and scope.get("method") in BODY_METHODS:
            try:
                receive = await self._capped(headers, receive)
            except asyncio.TimeoutError:
                await refuse(408, f"the request body stopped arriving (nothing for {BODY_TIMEOUT:g} s)", "body")
                return
            if receive is None:
                await refuse(413, f"request body too large (the limit is {self.max_body} bytes)", "body")
                return
        if set_cookie:
            inner_send = send

            async def send(message):  # noqa: F811 - the same send, with the cookie on the response start
                if message["type"] == "http.response.start":
                    message = {**message, "headers": list(message.get("headers", [])) + set_cookie}
                await inner_send(message)

        await self.app(scope, receive, send)

    async def _capped(self, headers: dict, receive):
        """The request body read in full up to the cap and replayed, or None when it is too large."""
        try:
            declared = int(headers.get("content-length", "0") or 0)
        except ValueError:
            declared = 0
        if declared > self.max_body:
            return None
        chunks, total = [], 0
        while True:
            message = await asyncio.wait_for(receive(), BODY_TIMEOUT)
            if message["type"] != "http.request":  # the client went away: let the app see it
                pending = [message]
                break
            chunks.append(message.get("body", b""))
            total += len(chunks[-1])
            if total > self.max_body:
                return None
            if not message.get("more_body", False):
                pending = [{"type": "http.request", "body": b"".join(chunks), "more_body": False}]
                break
        if pending[0]["type"] != "http.request":
            pending.insert(0, {"type": "http.request", "body": b"".join(chunks), "more_body": False})

        async def replay():
            return pending.pop(0) if pending else await receive()

        return replay


class DeadlineH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a deadline for each request head (line and headers).

    Armed when the connection opens and when a response completes (before pipelined requests are
    parsed), cancelled when a request head is complete or the connection becomes a websocket;
    when it fires the connection is closed. uvicorn's own keep-alive timer is reset by every byte,
    so a client sending one byte every few seconds kept its connection for ever.
    """

    head_timeout = HEAD_TIMEOUT
    _deadline: asyncio.TimerHandle | None = None

    def _arm(self) -> None:
        self._disarm()
        self._deadline = self.loop.call_later(self.head_timeout, self._expire)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None

    def _expire(self) -> None:
        self._deadline = None
        if not self.transport.is_closing():
            self.transport.close()

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def connection_lost(self, exc) -> None:
        self._disarm()
        super().connection_lost(exc)

    def handle_events(self) -> None:
        before = self.cycle
        super().handle_events()
        if self.cycle is not before:  # a request head arrived
            self._disarm()

    def handle_websocket_upgrade(self, event) -> None:
        self._disarm()
        super().handle_websocket_upgrade(event)

    def on_response_complete(self) -> None:
        self._arm()
        super().on_response_complete()
