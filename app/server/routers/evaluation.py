"""Evaluation: distinctness and resolution panels from a cached `lsm eval` result."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from . import models as M
from .deps import get_state

router = APIRouter(prefix="/api", tags=["eval"])


@router.get("/eval", response_model=M.EvalResponse,
            summary="The eval result for the loaded maps (figures when done); starts computing it if needed")
def get_eval(start: bool = True, state=Depends(get_state)):
    return state.eval_status(start=start)
