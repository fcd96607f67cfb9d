"""Voxels: inspect one, pick by ray (what a click in the viewer does), box selections, live events."""

from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, Depends, Path, Request
from fastapi.responses import StreamingResponse

from backend.errors import LSMError

from . import models as M
from .deps import get_state

router = APIRouter(prefix="/api", tags=["voxels"])


@router.get("/voxels/{map_id}/{row}", response_model=M.VoxelInfo,
            summary="One voxel: label, instance, RGB, similarity to the current query, five nearest labels")
def voxel(map_id: str, row: int = Path(ge=0), highlight: bool = False, state=Depends(get_state)):
    return state.voxel(map_id, row, highlight=highlight)


@router.post("/pick", response_model=M.PickResponse,
             summary="The voxel a ray hits first (a click in the viewer sends the same); highlights its instance")
def pick(req: M.PickRequest, state=Depends(get_state)):
    d = state.pick_ray(req.ray_origin, req.ray_direction)
    return {"hit": d is not None, "voxel": d}


@router.get("/pick", response_model=M.PickResponse, summary="The last picked voxel")
def last_pick(state=Depends(get_state)):
    d = state.last_pick
    return {"hit": d is not None, "voxel": d}


@router.post("/selection", response_model=M.SelectionResponse,
             summary="Voxels inside a screen rectangle under the current camera (shift-drag in the viewer)")
def select(req: M.SelectionRequest, state=Depends(get_state)):
    for v in (*req.screen_min, *req.screen_max):
        if not 0.0 <= v <= 1.0:
            raise LSMError("screen coordinates must be in [0, 1]", field="screen_min")
    cam = None
    if req.camera is not None:
        from app.viewer import camera_looking_at

        c = req.camera
        if sum((a - b) ** 2 for a, b in zip(c.position, c.look_at)) == 0:
            raise LSMError("camera look_at must differ from position", field="camera.look_at")
        cam = camera_looking_at(c.position, c.look_at, c.up, fov=c.fov, aspect=c.aspect)
    return state.select_rect(req.screen_min, req.screen_max, cam)


@router.get("/selection", response_model=M.SelectionResponse | None, summary="The last box selection")
def last_selection(state=Depends(get_state)):
    return state.last_selection


@router.delete("/selection", summary="Clear the selection and the picked-voxel highlight")
def clear_selection(state=Depends(get_state)) -> dict:
    state.clear_selection()
    return {"cleared": True}


@router.get("/camera", response_model=M.CameraResponse | None, summary="The last camera a browser reported")
def camera(state=Depends(get_state)):
    return state.camera


@router.post("/camera", response_model=M.CameraResponse, summary="Move the camera: preset (top, oblique, reset) or pose")
def set_camera(req: M.CameraRequest, state=Depends(get_state)):
    if state.viewer is None:
        raise LSMError("no viewer is running", status=409)
    if req.position is not None or req.look_at is not None:
        if req.position is None or req.look_at is None:
            raise LSMError("a camera pose needs both position and look_at", field="look_at")
        if sum((a - b) ** 2 for a, b in zip(req.position, req.look_at)) == 0:
            raise LSMError("look_at must differ from position", field="look_at")
        return state.viewer.set_camera(None, position=req.position, look_at=req.look_at, up=req.up)
    return state.viewer.set_camera(req.preset or "oblique")


@router.get("/events", summary="Server-sent events: pick, selection, camera, job progress, status")
async def events(request: Request, state=Depends(get_state)):
    bus = state.events
    q = bus.subscribe()
    closing = getattr(request.app.state, "closing", lambda: False)

    async def stream():
        try:
            yield "retry: 1000\n\n"
            for ev in list(bus.last.values()):
                if ev["type"] in ("status", "job"):
                    yield f"event: {ev['type']}\ndata: {json.dumps(ev)}\n\n"
            idle = 0.0
            while True:
                if closing() or await request.is_disconnected():
                    break
                try:
                    ev = await asyncio.wait_for(q.get(), timeout=0.5)
                except asyncio.TimeoutError:
                    idle += 0.5
                    if idle >= 10.0:
                        idle = 0.0
                        yield ": keep-alive\n\n"
                    continue
                yield f"event: {ev['type']}\ndata: {json.dumps(ev)}\n\n"
        finally:
            bus.unsubscribe(q)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
