"""The dashboard's state and operations, without web code (app/server turns HTTP into these calls).

- ``maps``: the catalogue (map headers), loaded maps, encoders, shared caches;
- ``session``: one :class:`Session` per browser tab, the bounded :class:`SessionManager`, follow links;
- ``jobs``: background :class:`Job` and the :class:`EventBus` behind the page's event stream;
- ``colouring``, ``inspect``, ``panels``: pure functions of a session's results (colours and
  legend; voxel details, ray pick, box selection; PR curve, histograms, per-class table);
- ``exports``: PNG / PLY / CSV / JSON of a session; ``eval_panels`` (+ ``evalworker``): the shared
  background evaluation;
- ``hub``: :class:`Services`, all of the above wired together (and to the viewer).
"""

from .hub import Services
from .session import Session, SessionManager

__all__ = ["Services", "Session", "SessionManager"]
