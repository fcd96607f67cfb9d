"""One thin APIRouter per resource ("bigger applications" layout); ``ALL`` in the order they are mounted."""

from . import camera, evaluation, events, export, maps, pages, projection, proxy, query, sessions, view, voxels

ALL = (maps.router, sessions.router, view.router, query.router, voxels.router, camera.router, events.router,
       evaluation.router, export.router, projection.router, proxy.router, pages.router)
