"""Evaluation: distinctness and resolution panels from a cached `lsm eval` result (shared by every tab)."""

from __future__ import annotations

from fastapi import APIRouter

import app.server.models as M
from ..deps import ServicesDep, ShownDep

router = APIRouter(prefix="/api", tags=["eval"])


@router.get("/eval", response_model=M.EvalResponse,
            summary="The eval result for the loaded maps (figures for the tab's main map); starts computing it")
def get_eval(services: ServicesDep, session: ShownDep, start: bool = True):
    return services.eval.status(services.catalogue.info(session.main_id), start=start)
