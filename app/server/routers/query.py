"""Queries: run one, move its threshold, recolour, and the numbers behind the query panels."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query

from . import models as M
from .deps import get_state

router = APIRouter(prefix="/api", tags=["query"])


def params_of(req: M.QueryRequest):
    from app.state import QueryParams

    pp = req.postprocess
    return QueryParams(text=req.text, mode=req.mode, templates=req.templates, threshold=req.threshold,
                       negatives=req.negatives, postprocess=pp.where, closing=pp.closing, blur=pp.blur,
                       thr=pp.threshold, dilation=pp.dilation, relevancy_negatives=tuple(req.relevancy_negatives),
                       temperature=req.temperature, cutoff=req.cutoff, gt_mode=req.gt.mode,
                       gt_labels=tuple(req.gt.labels), include_void=req.gt.include_void)


@router.post("/query", response_model=M.QueryResponse,
             summary="Run a query on the shown map(s); returns after the new colours are queued for the viewer")
def run_query(req: M.QueryRequest, state=Depends(get_state)):
    return state.run(params_of(req), main_id=req.map_id)


@router.get("/query", response_model=M.QueryResponse, summary="The current query and its results")
def current_query(state=Depends(get_state)):
    out = state.summary()
    out["legend"] = state.legend()
    return out


@router.post("/query/threshold", response_model=M.QueryResponse,
             summary="Move the threshold (threshold mode: tau; relevancy mode: cut-off) without re-embedding")
def move_threshold(req: M.ThresholdRequest, state=Depends(get_state)):
    return state.set_threshold(req.value)


@router.post("/colour", response_model=M.Legend, summary="Colour the voxels by match, score, GT, RGB or TP/FP/FN/TN")
def colour(req: M.ColourRequest, state=Depends(get_state)):
    return state.set_colour(req.colour_by, score_range=req.score_range, fixed_range=req.fixed_range)


@router.get("/panels", response_model=M.PanelsResponse,
            summary="PR curve of the cosine score, Otsu's threshold, histograms split GT+ / GT-")
def panels(slot: int = Query(0, ge=0, le=1, description="0 = main map, 1 = compare map"), state=Depends(get_state)):
    return state.panels(slot)


@router.get("/classes", response_model=M.ClassesResponse,
            summary="Per-class queryability of the main map under the current mode (computed in the background)")
def classes(state=Depends(get_state)):
    return state.classes()
