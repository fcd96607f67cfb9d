"""Evaluation: distinctness and resolution panels from a cached `lsm eval` result (shared by every tab).

Only ``POST /api/eval`` starts the computation (it writes the per-user eval cache, ``~/.cache/lsm-inspector/eval/``); ``GET`` only reads,
so a cross-site link or image tag cannot start it (issue 12 §4: no GET has a side effect).
"""

from __future__ import annotations

from fastapi import APIRouter

import app.server.models as M
from ..deps import ServicesDep, ShownDep

router = APIRouter(prefix="/api", tags=["eval"])


@router.get("/eval", response_model=M.EvalResponse,
            summary="The eval result for the loaded maps (figures for the tab's main map); never starts it")
def get_eval(services: ServicesDep, session: ShownDep):
    return services.eval.status(services.catalogue.info(session.main_id), start=False)


@router.post("/eval", response_model=M.EvalResponse,
             summary="Start computing the eval result unless it is running or cached; its status as GET")
def start_eval(services: ServicesDep, session: ShownDep):
    return services.eval.status(services.catalogue.info(session.main_id), start=True)
