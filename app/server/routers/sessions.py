"""Sessions: this tab's whole state, the live sessions, follow mode."""

from __future__ import annotations

from fastapi import APIRouter

import app.server.models as M
from ..deps import ServicesDep, SessionDep

router = APIRouter(prefix="/api", tags=["sessions"])


@router.get("/session", response_model=M.SessionState,
            summary="This tab's state (its presenter's while it follows one) and its follow links")
def session_state(session: SessionDep, services: ServicesDep):
    return services.sessions.state(session)


@router.get("/sessions", response_model=M.SessionsResponse, summary="The live sessions (for the follow picker)")
def sessions(services: ServicesDep, session: SessionDep):
    return services.sessions.listing()


@router.post("/session/follow", response_model=M.SessionState,
             summary="Follow another session (read-only mirror of its query, colours and camera), or stop (null)")
def follow(req: M.FollowRequest, session: SessionDep, services: ServicesDep):
    return services.sessions.follow(session.id, req.presenter)
