"""Exports of a tab: PNG of its 3D view with the legend, PLY of its coloured voxels, CSV/JSON metrics.

``GET /api/export/<file>`` returns the file as a download; ``POST /api/export`` writes it into
the server's export folder (atomically) under a validated name.
"""

from __future__ import annotations

from fastapi import APIRouter, Query
from fastapi.responses import Response


from app.services import exports

import app.server.models as M
from ..deps import ServicesDep, SessionDep, ShownDep

router = APIRouter(prefix="/api/export", tags=["export"])


def _build(shown, kind: str, width=None, height=None, scale: int = 1, transparent: bool = False) -> bytes:
    """The export of what the tab shows (the presenter's scene when following); the PNG is drawn
    on the server (app/services/exports.render_view), no browser needed."""
    return exports.build(shown, kind, width=width, height=height, scale=scale, transparent=transparent)


def _download(data: bytes, kind: str, stem: str) -> Response:
    return Response(data, media_type=exports.MEDIA[kind],
                    headers={"Content-Disposition": f'attachment; filename="{stem}.{kind}"'})


@router.get("/view.png", summary="PNG of the tab's 3D view (drawn on the server along its camera) with a legend",
            response_class=Response, responses={200: {"content": {"image/png": {}}}})
def view_png(shown: ShownDep, width: int | None = Query(None, ge=64, le=4096),
             height: int | None = Query(None, ge=64, le=4096),
             scale: int = Query(1, ge=1, le=4, description="pixels per view pixel: 1, 2 or 4"),
             transparent: bool = Query(False, description="alpha 0 where no voxel is drawn"),
             name: str | None = None):
    stem = exports.export_stem(shown, name)
    return _download(_build(shown, "png", width, height, scale, transparent), "png", stem)


@router.get("/voxels.ply", summary="PLY point cloud of the voxel centres in their current colours",
            response_class=Response)
def voxels_ply(session: SessionDep, shown: ShownDep, services: ServicesDep, name: str | None = None):
    return _download(_build(shown, "ply"), "ply", exports.export_stem(shown, name))


@router.get("/metrics.csv", summary="The tab's query metrics, one row per shown map", response_class=Response)
def metrics_csv(session: SessionDep, shown: ShownDep, services: ServicesDep, name: str | None = None):
    return _download(_build(shown, "csv"), "csv", exports.export_stem(shown, name))


@router.get("/metrics.json", summary="The tab's query, its options and metrics", response_class=Response)
def metrics_json(session: SessionDep, shown: ShownDep, services: ServicesDep, name: str | None = None):
    return _download(_build(shown, "json"), "json", exports.export_stem(shown, name))


@router.post("", response_model=M.ExportResponse, summary="Write an export into the server's export folder")
def save(req: M.ExportRequest, session: SessionDep, shown: ShownDep, services: ServicesDep):
    stem = exports.export_stem(shown, req.name)
    data = _build(shown, req.kind, req.width, req.height, req.scale, req.transparent)
    # never replace a file silently: without overwrite the publishing os.link itself refuses (409), no race
    target = exports.save(services.export_dir, stem, req.kind, data, overwrite=req.overwrite)
    return {"kind": req.kind, "path": str(target), "bytes": len(data)}
