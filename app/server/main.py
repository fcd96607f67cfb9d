"""``create_app(state)``: the FastAPI application of the dashboard."""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

import httpx
from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from . import errors, evaluation, export, maps, pages, proxy, query, voxels

if TYPE_CHECKING:  # pragma: no cover
    from app.state import AppState


def create_app(state: "AppState", *, title: str = "LSM Inspector") -> FastAPI:
    """The dashboard app for ``state``: JSON API under /api, the page at /, the viewer under /viewer/."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.http = httpx.AsyncClient(timeout=httpx.Timeout(30.0),
                                           limits=httpx.Limits(max_keepalive_connections=0))
        try:
            yield
        finally:
            await app.state.http.aclose()

    from backend import __version__

    app = FastAPI(title=title, version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None,
                  openapi_url="/openapi.json",
                  description="Evaluate and explore latent semantic maps: queries, queryability, distinctness. "
                              "Every error is a JSON body {error, field} with a 4xx status.")
    app.state.lsm = state
    errors.install(app)
    for r in (maps.router, query.router, voxels.router, evaluation.router, export.router, proxy.router,
              pages.router):
        app.include_router(r)
    app.mount("/static", StaticFiles(directory=str(pages.STATIC)), name="static")
    return app
