"""The page, its static assets, plotly.js from the plotly package, and an offline /docs page."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, RedirectResponse

router = APIRouter(include_in_schema=False)

STATIC = Path(__file__).resolve().parents[3] / "static"


def plotly_js() -> Path:
    import plotly

    return Path(plotly.__file__).resolve().parent / "package_data" / "plotly.min.js"


@router.get("/")
def index() -> FileResponse:
    return FileResponse(STATIC / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})


@router.get("/index.html")
def index_html() -> RedirectResponse:
    return RedirectResponse("/")


@router.get("/vendor/plotly.min.js")
def plotly() -> FileResponse:
    return FileResponse(plotly_js(), media_type="application/javascript",
                        headers={"Cache-Control": "public, max-age=86400"})


@router.get("/docs")
def docs() -> FileResponse:
    """API reference rendered in the page from /openapi.json (FastAPI's default docs need a CDN)."""
    return FileResponse(STATIC / "docs.html", media_type="text/html")
