"""Voxels of a tab's view: inspect one, pick by ray (what a click in the viewer does), box selections."""

from __future__ import annotations

from fastapi import APIRouter, Path

from backend.errors import LSMError

from app.viewer import camera_looking_at

import app.server.models as M
from ..deps import MutableDep, ServicesDep, ShownDep

router = APIRouter(prefix="/api", tags=["voxels"])


@router.get("/voxels/{map_id}/{row}", response_model=M.VoxelInfo,
            summary="One voxel: label, instance, RGB, similarity to the current query, five nearest labels")
def voxel(map_id: str, session: ShownDep, row: int = Path(ge=0)):
    return session.voxel(map_id, row, highlight=False)


@router.post("/voxels/{map_id}/{row}", response_model=M.VoxelInfo,
             summary="The same as GET, and highlight the voxel's instance in the tab's view (a GET never changes it)")
def voxel_highlight(map_id: str, session: MutableDep, row: int = Path(ge=0)):
    return session.voxel(map_id, row, highlight=True)


@router.post("/pick", response_model=M.PickResponse,
             summary="The voxel a ray hits first (a click in the viewer sends the same); highlights its instance")
def pick(req: M.PickRequest, session: MutableDep):
    d = session.pick_ray(req.ray_origin, req.ray_direction)
    return {"hit": d is not None, "voxel": d}


@router.get("/pick", response_model=M.PickResponse, summary="The last picked voxel")
def last_pick(session: ShownDep):
    d = session.last_pick
    return {"hit": d is not None, "voxel": d}


@router.post("/selection", response_model=M.SelectionResponse,
             summary="Voxels inside a screen rectangle under a camera (default: the tab's; shift-drag in the viewer)")
def select(req: M.SelectionRequest, session: MutableDep, services: ServicesDep):
    for v in (*req.screen_min, *req.screen_max):
        if not 0.0 <= v <= 1.0:
            raise LSMError("screen coordinates must be in [0, 1]", field="screen_min")
    if req.camera is not None:
        c = req.camera
        if sum((a - b) ** 2 for a, b in zip(c.position, c.look_at)) == 0:
            raise LSMError("camera look_at must differ from position", field="camera.look_at")
        cam = camera_looking_at(c.position, c.look_at, c.up, fov=c.fov, aspect=c.aspect)
    else:
        cam = services.browser_camera(session)
        if cam is None:
            raise LSMError("no browser camera known yet for this tab: open the dashboard, or pass camera",
                           field="camera", status=409)
    return session.select_rect(req.screen_min, req.screen_max, cam)


@router.get("/selection", response_model=M.SelectionResponse | None, summary="The last box selection")
def last_selection(session: ShownDep):
    return session.last_selection


@router.delete("/selection", summary="Clear the selection and the picked-voxel highlight")
def clear_selection(session: MutableDep) -> dict:
    session.clear_selection()
    return {"cleared": True}
