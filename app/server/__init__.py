"""The FastAPI application: JSON API, the page, and a reverse proxy to the viser viewer.

``create_app(state)`` builds it ("bigger applications" layout: one APIRouter per resource in
this package, the shared :class:`app.state.AppState` handed to routes by a dependency).
"""

from __future__ import annotations


def create_app(state, **kwargs):
    """Build the FastAPI app serving ``state`` (see :func:`app.server.main.create_app`)."""
    from .main import create_app as _create

    return _create(state, **kwargs)


__all__ = ["create_app"]
