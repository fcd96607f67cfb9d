"""Dependencies: the application state handed to every route."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import Request

if TYPE_CHECKING:  # pragma: no cover
    from app.state import AppState


def get_state(request: Request) -> "AppState":
    return request.app.state.lsm
