"""The FastAPI application: JSON API, the page, and a reverse proxy to the viser viewer.

``create_app(services)`` builds it ("bigger applications" layout: one APIRouter per resource in
``routers/``, the shared :class:`app.services.Services` and the tab's session handed to routes by
the typed dependencies of ``deps.py``).
"""

from __future__ import annotations

from .main import create_app

__all__ = ["create_app"]
