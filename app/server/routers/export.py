"""Exports of a tab: PNG of its 3D view with the legend, PLY of its coloured voxels, CSV/JSON metrics.

``GET /api/export/<file>`` returns the file as a download; ``POST /api/export`` writes it into
the server's export folder (atomically) under a validated name.
"""

from __future__ import annotations

from fastapi import APIRouter, Query
from fastapi.responses import Response

from backend.errors import LSMError

from app.services import exports

import app.server.models as M
from ..deps import ServicesDep, SessionDep, ShownDep

router = APIRouter(prefix="/api/export", tags=["export"])


def _build(services, session, shown, kind: str, width=None, height=None) -> bytes:
    render = None
    if kind == "png":
        def render():  # the tab's own browser renders what it shows (the presenter's scene when following)
            return services.render(session, width=width, height=height)
    return exports.build(shown, kind, render=render)


def _download(data: bytes, kind: str, stem: str) -> Response:
    return Response(data, media_type=exports.MEDIA[kind],
                    headers={"Content-Disposition": f'attachment; filename="{stem}.{kind}"'})


@router.get("/view.png", summary="PNG of the tab's 3D view (its browser's render of its camera) with a legend",
            response_class=Response, responses={200: {"content": {"image/png": {}}}})
def view_png(session: SessionDep, shown: ShownDep, services: ServicesDep,
             width: int | None = Query(None, ge=64, le=4096), height: int | None = Query(None, ge=64, le=4096),
             name: str | None = None):
    stem = exports.export_stem(shown, name)
    return _download(_build(services, session, shown, "png", width, height), "png", stem)


@router.get("/voxels.ply", summary="PLY point cloud of the voxel centres in their current colours",
            response_class=Response)
def voxels_ply(session: SessionDep, shown: ShownDep, services: ServicesDep, name: str | None = None):
    return _download(_build(services, session, shown, "ply"), "ply", exports.export_stem(shown, name))


@router.get("/metrics.csv", summary="The tab's query metrics, one row per shown map", response_class=Response)
def metrics_csv(session: SessionDep, shown: ShownDep, services: ServicesDep, name: str | None = None):
    return _download(_build(services, session, shown, "csv"), "csv", exports.export_stem(shown, name))


@router.get("/metrics.json", summary="The tab's query, its options and metrics", response_class=Response)
def metrics_json(session: SessionDep, shown: ShownDep, services: ServicesDep, name: str | None = None):
    return _download(_build(services, session, shown, "json"), "json", exports.export_stem(shown, name))


@router.post("", response_model=M.ExportResponse, summary="Write an export into the server's export folder")
def save(req: M.ExportRequest, session: SessionDep, shown: ShownDep, services: ServicesDep):
    stem = exports.export_stem(shown, req.name)
    name = f"{stem}.{req.kind}"
    if not req.overwrite and (services.export_dir / name).exists():  # never replace a file silently
        raise LSMError(f"{name} already exists in the export folder; choose another name or pass overwrite: true",
                       field="name", status=409)
    data = _build(services, session, shown, req.kind, req.width, req.height)
    target = exports.save(services.export_dir, stem, req.kind, data)
    return {"kind": req.kind, "path": str(target), "bytes": len(data)}
