"""``create_app(services)``: the FastAPI application of the dashboard."""

from __future__ import annotations

import contextlib
from typing import Sequence

import httpx
from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from backend import __version__

from app.services import Services

from .errors import install as install_errors
from .routers import ALL, pages
from .security import MAX_BODY, Guard


def create_app(services: Services, *, title: str = "LSM Inspector", bind: str = "127.0.0.1", port: int = 0,
               allow_hosts: Sequence[str] = (), token: str | None = None, max_body: int = MAX_BODY) -> FastAPI:
    """The dashboard app for ``services``: JSON API under /api, the page at /, the viewer under /viewer/.

    Every request and websocket goes through :class:`app.server.security.Guard` first: Host allow-list
    for ``bind`` and ``allow_hosts``, same-origin check, ``token`` when given, bodies up to ``max_body``.
    """

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.http = httpx.AsyncClient(timeout=httpx.Timeout(30.0),
                                           limits=httpx.Limits(max_keepalive_connections=0))
        try:
            yield
        finally:
            await app.state.http.aclose()

    app = FastAPI(title=title, version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None,
                  openapi_url="/openapi.json",
                  description="Evaluate and explore latent semantic maps: queries, queryability, distinctness. "
                              "Each browser tab is a session: its /api requests carry the header X-LSM-Session. "
                              "Every error is a JSON body {error, field} with a 4xx status.")
    app.state.services = services
    install_errors(app)
    for r in ALL:
        app.include_router(r)
    app.mount("/static", StaticFiles(directory=str(pages.STATIC)), name="static")
    app.add_middleware(Guard, bind=bind, port=port, allow_hosts=allow_hosts, token=token, max_body=max_body)
    return app
