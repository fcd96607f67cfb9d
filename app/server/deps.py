"""Typed dependencies of the routes: the services, the tab's session, the viewer.

- ``ServicesDep``: the :class:`app.services.Services` of the app;
- ``SessionDep``: the tab's own session, from the ``X-LSM-Session`` header (400 when it is
  missing or malformed; an unknown valid id is a new session with the defaults);
- ``ShownDep``: the session whose state the tab shows (its presenter while it follows one):
  for the routes that only read;
- ``MutableDep``: the tab's own session for routes that change it (409 while it follows);
- ``ViewerDep``: the viewer (409 when the server runs without one).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Request

from backend.errors import LSMError

from app.services import Services, Session
from app.services.session import check_session_id
from app.viewer import Viewer

SESSION_HEADER = "X-LSM-Session"


def get_services(request: Request) -> Services:
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]


def get_session(services: ServicesDep,
                x_lsm_session: Annotated[str | None, Header(description="the tab's session id")] = None) -> Session:
    if x_lsm_session is None:
        raise LSMError(f"missing {SESSION_HEADER} header: every /api request of a tab names its session",
                       field=SESSION_HEADER)
    return services.session(check_session_id(x_lsm_session, field=SESSION_HEADER))


SessionDep = Annotated[Session, Depends(get_session)]


def get_shown(services: ServicesDep, session: SessionDep) -> Session:
    shown = services.sessions.shown(session)
    if shown is not session:
        shown.ensure_view()
    return shown


ShownDep = Annotated[Session, Depends(get_shown)]


def get_mutable(services: ServicesDep, session: SessionDep) -> Session:
    services.sessions.read_only(session)
    return session


MutableDep = Annotated[Session, Depends(get_mutable)]


def get_viewer(services: ServicesDep) -> Viewer:
    return services.require_viewer()


ViewerDep = Annotated[Viewer, Depends(get_viewer)]
