"""The camera of a tab's 3D view."""

from __future__ import annotations

from fastapi import APIRouter

from backend.errors import LSMError

import app.server.models as M
from ..deps import MutableDep, ShownDep, ViewerDep

router = APIRouter(prefix="/api", tags=["camera"])


@router.get("/camera", response_model=M.CameraResponse | None, summary="The last camera this tab's viewer reported")
def camera(session: ShownDep):
    return session.camera


@router.post("/camera", response_model=M.CameraResponse,
             summary="Move this tab's camera: preset (top, oblique, reset) or pose")
def set_camera(req: M.CameraRequest, session: MutableDep, viewer: ViewerDep):
    if req.position is not None or req.look_at is not None:
        if req.position is None or req.look_at is None:
            raise LSMError("a camera pose needs both position and look_at", field="look_at")
        if sum((a - b) ** 2 for a, b in zip(req.position, req.look_at)) == 0:
            raise LSMError("look_at must differ from position", field="look_at")
        return session.set_camera(None, position=req.position, look_at=req.look_at, up=req.up)
    return session.set_camera(req.preset or "oblique")
