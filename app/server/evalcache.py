"""The eval result behind the distinctness panels (filled in below once backend.evaluation exists)."""

from __future__ import annotations


def status(state, *, start: bool = True) -> dict:
    return {"status": "idle", "progress": 0.0, "message": "evaluation not available yet", "error": None,
            "elapsed_s": 0.0}
