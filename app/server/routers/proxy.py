"""Reverse proxy for the viser viewer under ``/viewer/``: one origin serves page, API and 3D view.

viser listens on 127.0.0.1 only. Its client (a single self-contained index.html) derives its
websocket URL from its own location without the query string: a tab loads it at
``/viewer/s/<sid>/?hideViserLogo`` and then connects ``ws://<host>/viewer/s/<sid>``. That socket is
bridged here to viser's at ``/s/<sid>`` (``websockets`` client upstream, FastAPI WebSocket towards
the browser, viser's versioned sub-protocol kept), and the viewer reads the session back from
that path (``app.viewer.scene.client_request_path``). The plain ``/viewer/`` still works: a client
without a session, which is shown nothing. HTTP requests are forwarded with httpx.
"""

from __future__ import annotations

import asyncio
import contextlib

import httpx
import websockets
import websockets.asyncio.client
from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect

from app.viewer import SESSION_RE

from ..security import TOKEN_PARAM

router = APIRouter(tags=["viewer"], include_in_schema=False)

HOP = {"connection", "keep-alive", "transfer-encoding", "upgrade", "content-length", "server", "date"}


def _upstream(request_or_ws) -> tuple[str, str]:
    viewer = request_or_ws.app.state.services.viewer
    if viewer is None:
        raise RuntimeError("no viewer")
    return f"http://127.0.0.1:{viewer.port}", f"ws://127.0.0.1:{viewer.port}"


@router.get("/viewer")
async def viewer_root() -> RedirectResponse:
    return RedirectResponse("/viewer/", status_code=307)


@router.get("/viewer/s/{sid}")
async def viewer_session_root(sid: str, request: Request) -> RedirectResponse:
    q = f"?{request.url.query}" if request.url.query else ""
    return RedirectResponse(f"/viewer/s/{sid}/{q}", status_code=307)


@router.get("/viewer/s/{sid}/{path:path}")
async def viewer_session_http(sid: str, path: str, request: Request) -> Response:
    """viser's page and files for one session's tab (the same files for every session)."""
    if not SESSION_RE.match(sid):
        return Response(b'{"error": "invalid session id in the viewer path", "field": "session"}', status_code=400,
                        media_type="application/json")
    return await _forward(path, request)


@router.get("/viewer/{path:path}")
async def viewer_http(path: str, request: Request) -> Response:
    return await _forward(path, request)


async def _forward(path: str, request: Request) -> Response:
    try:
        base, _ = _upstream(request)
    except RuntimeError:
        return Response(b'{"error": "no viewer is running", "field": null}', status_code=503,
                        media_type="application/json")
    client: httpx.AsyncClient = request.app.state.http
    url = f"{base}/{path}"
    headers = {"accept-encoding": request.headers.get("accept-encoding", "identity")}
    try:
        params = [(k, v) for k, v in request.query_params.multi_items() if k != TOKEN_PARAM]  # the token stays here
        async with client.stream("GET", url, params=params, headers=headers) as r:
            body = b"".join([chunk async for chunk in r.aiter_raw()])
            out_headers = {k: v for k, v in r.headers.items() if k.lower() not in HOP}
            out_headers["cache-control"] = "no-cache"
            return Response(body, status_code=r.status_code, headers=out_headers)
    except httpx.HTTPError as e:
        return Response(f'{{"error": "viewer unreachable: {e.__class__.__name__}", "field": null}}'.encode(),
                        status_code=502, media_type="application/json")


async def _bridge(ws: WebSocket, upstream_path: str = "/") -> None:
    try:
        _, base = _upstream(ws)
    except RuntimeError:
        await ws.close(code=1011)
        return
    protocols = list(ws.scope.get("subprotocols") or [])
    try:
        upstream = await websockets.asyncio.client.connect(
            base + upstream_path, subprotocols=protocols or None, max_size=None, compression=None, open_timeout=10,
            ping_interval=None, close_timeout=2)
    except Exception:  # noqa: BLE001 - viewer down: refuse the socket
        await ws.close(code=1011)
        return
    await ws.accept(subprotocol=upstream.subprotocol)

    async def browser_to_viewer() -> None:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            if msg.get("bytes") is not None:
                await upstream.send(msg["bytes"])
            elif msg.get("text") is not None:
                await upstream.send(msg["text"])

    async def viewer_to_browser() -> None:
        async for data in upstream:
            if isinstance(data, (bytes, bytearray, memoryview)):
                await ws.send_bytes(bytes(data))
            else:
                await ws.send_text(data)

    tasks = [asyncio.create_task(browser_to_viewer()), asyncio.create_task(viewer_to_browser())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, websockets.ConnectionClosed,
                                     RuntimeError, Exception):
                await t
        code = upstream.close_code or 1000
        with contextlib.suppress(Exception):
            await upstream.close()
        with contextlib.suppress(Exception):
            await ws.close(code=code if 1000 <= code < 5000 and code not in (1005, 1006) else 1000)


@router.websocket("/viewer/s/{sid}")
async def viewer_session_ws(ws: WebSocket, sid: str) -> None:
    """The viewer socket of one session's tab: viser sees it at /s/<sid> and ties the client to the session."""
    if not SESSION_RE.match(sid):
        await ws.close(code=1008)
        return
    await _bridge(ws, f"/s/{sid}")


@router.websocket("/viewer/s/{sid}/")
async def viewer_session_ws_slash(ws: WebSocket, sid: str) -> None:
    await viewer_session_ws(ws, sid)


@router.websocket("/viewer")
async def viewer_ws(ws: WebSocket) -> None:
    await _bridge(ws)


@router.websocket("/viewer/")
async def viewer_ws_slash(ws: WebSocket) -> None:
    await _bridge(ws)
