"""What a tab's 3D view shows: its map(s) and the height cut."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field

import app.server.models as M
from ..deps import MutableDep, ShownDep

router = APIRouter(prefix="/api", tags=["view"])


@router.post("/view", summary="Show a map (and optionally a second one beside it); re-runs the current query")
def set_view(req: M.ViewRequest, session: MutableDep) -> dict:
    out = session.show(req.main_id, req.compare_id)
    return {"main_id": out["main_id"], "compare_id": out["compare_id"], "query": out.get("query"),
            "legend": out.get("legend") or session.legend, "cut": out.get("cut")}


@router.post("/view/cut", response_model=M.CutState,
             summary="Height cut of the 3D view: hide the ceiling (auto), show everything (none), or cut at z")
def set_cut(req: M.CutRequest, session: MutableDep):
    return session.set_cut(req.mode, req.z)


@router.get("/view/cut", response_model=M.CutState, summary="The current height cut")
def get_cut(session: ShownDep):
    return session.cut_state()


class StyleRequest(BaseModel):
    """What to change of the 3D view's look; a field left out keeps its value."""

    model_config = ConfigDict(extra="forbid")
    point_scale: float | None = Field(None, description="point size, times the cell size (0.2-4)")
    shaded: bool | None = Field(None, description="voxels lit by their neighbours' occupancy")
    background: str | None = Field("keep", description="#rrggbb, or null for the default (white)")
    rgb_tint: bool | None = Field(None, description="non-matches (and TN) scaled by their RGB brightness")
    points: int | None = Field(None, description="point budget: at most this many voxels drawn per map (an overview "
                                                 "subsample beyond it, refined where the view looks)")


@router.post("/view/style", summary="The 3D view's look: point size, shading, background, RGB-tinted non-matches, "
                                   "point budget")
def set_style(req: StyleRequest, session: MutableDep) -> dict:
    return session.set_style(point_scale=req.point_scale, shaded=req.shaded, background=req.background,
                             rgb_tint=req.rgb_tint, points=req.points)


@router.get("/view/style", summary="The 3D view's look")
def get_style(session: ShownDep) -> dict:
    return session.style()
