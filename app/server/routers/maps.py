"""Maps: list, details, the label set, and what the viewer shows."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from backend.labels import template_sets
from backend.query import MODES

from . import models as M
from .deps import get_state

router = APIRouter(prefix="/api", tags=["maps"])


@router.get("/status", response_model=M.StatusResponse, summary="Encoders, loaded maps, viewer clients")
def status(state=Depends(get_state)):
    s = state.status()
    s["viewer_port"] = state.viewer.port if state.viewer else None
    return s


@router.get("/maps", response_model=M.MapsResponse, summary="Every map the server was started with")
def list_maps(state=Depends(get_state)):
    return {"maps": [i.as_dict() for i in state.infos.values()], "main_id": state.main_id,
            "compare_id": state.compare_id, "errors": state.load_errors}


@router.get("/maps/{map_id}", response_model=M.MapDetail, summary="One map: metadata, label counts, bounds")
def map_detail(map_id: str, state=Depends(get_state)):
    info = state.info(map_id)
    m = state.get_map(map_id)
    p = m.positions
    return {**info.as_dict(), "loaded": True, "labels": m.label_counts(),
            "bounds": {"min": p.min(axis=0).tolist(), "max": p.max(axis=0).tolist()},
            "origin": [float(v) for v in m.origin]}


@router.get("/labels", response_model=M.LabelsResponse, summary="The label set (names, colours), template sets, modes")
def labels(state=Depends(get_state)):
    from app.state import labels_payload

    first = next(iter(state.infos.values()))
    return {**labels_payload(first.label_set), "templates": list(template_sets()), "modes": list(MODES)}


@router.post("/view", summary="Show a map (and optionally a second one beside it); re-runs the current query")
def set_view(req: M.ViewRequest, state=Depends(get_state)) -> dict:
    out = state.show(req.main_id, req.compare_id)
    return {"main_id": out["main_id"], "compare_id": out["compare_id"], "query": out.get("query"),
            "legend": out.get("legend") or state.legend(), "cut": out.get("cut")}


@router.post("/view/cut", response_model=M.CutState,
             summary="Height cut of the 3D view: hide the ceiling (auto), show everything (none), or cut at z")
def set_cut(req: M.CutRequest, state=Depends(get_state)):
    return state.set_cut(req.mode, req.z)


@router.get("/view/cut", response_model=M.CutState, summary="The current height cut")
def get_cut(state=Depends(get_state)):
    from backend.errors import LSMError

    if state.viewer is None:
        raise LSMError("no viewer is running", status=409)
    return state.cut_state()
