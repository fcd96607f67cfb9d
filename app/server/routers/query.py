"""Queries of a tab: run one, move its threshold, recolour, the numbers behind the query panels."""

from __future__ import annotations

from fastapi import APIRouter, Query

from backend.query import QueryParams, TruthParams

import app.server.models as M
from ..deps import MutableDep, ServicesDep, ShownDep

router = APIRouter(prefix="/api", tags=["query"])


@router.post("/query", response_model=M.QueryResponse,
             summary="Run a query on the shown map(s); returns after the new colours are queued for the viewer")
def run_query(req: M.QueryRequest, session: MutableDep):
    body = req.model_dump(exclude={"map_id", "gt"})
    return session.run(QueryParams.from_dict(body), TruthParams.from_dict(req.gt.model_dump()), map_id=req.map_id)


@router.get("/query", response_model=M.QueryResponse, summary="The current query and its results")
def current_query(session: ShownDep):
    return {**session.summary(), "legend": session.legend}


@router.post("/query/threshold", response_model=M.QueryResponse,
             summary="Move the mode's movable threshold (threshold: tau; relevancy: cut-off) without new scores")
def move_threshold(req: M.ThresholdRequest, session: MutableDep):
    return session.set_threshold(req.value)


@router.post("/colour", response_model=M.Legend,
             summary="Colour the voxels by match, score, GT, RGB or TP/FP/FN/TN (the latest request wins)")
def colour(req: M.ColourRequest, session: MutableDep):
    return session.set_colour(req.colour_by, score_range=req.score_range, fixed_range=req.fixed_range)


@router.get("/panels", response_model=M.PanelsResponse,
            summary="PR curve of the cosine score, Otsu's threshold, histograms split GT+ / GT-")
def panels(session: ShownDep, slot: int = Query(0, ge=0, le=1, description="0 = main map, 1 = compare map")):
    return session.panels(slot)


@router.get("/classes", response_model=M.ClassesResponse,
            summary="Per-class queryability of the main map under the current mode (computed in the background)")
def classes(session: ShownDep, services: ServicesDep):
    return services.classes(session)
