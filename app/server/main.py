"""``create_app(services)``: the FastAPI application of the dashboard."""

from __future__ import annotations

import contextlib

import httpx
from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from backend import __version__

from app.services import Services

from .errors import install as install_errors
from .routers import ALL, pages


def create_app(services: Services, *, title: str = "LSM Inspector") -> FastAPI:
    """The dashboard app for ``services``: JSON API under /api, the page at /, the viewer under /viewer/."""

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
    return app
