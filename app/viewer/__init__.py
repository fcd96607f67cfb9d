"""The 3D view (viser): ``scene`` (the viewer and pointer geometry) and ``colours`` (the palette)."""

from .colours import *  # noqa: F401,F403
from .scene import *  # noqa: F401,F403
