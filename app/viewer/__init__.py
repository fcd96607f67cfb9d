"""The 3D view (viser): ``scene`` (server, per-client scenes), ``geometry`` (cameras, picking) and ``colours``."""

from .colours import *  # noqa: F401,F403
from .geometry import *  # noqa: F401,F403
from .scene import *  # noqa: F401,F403
