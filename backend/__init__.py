"""LSM Inspector backend: maps, importers, text encoders, queries and metrics (no web code)."""

__version__ = "0.1.0"

from .errors import LSMError  # noqa: E402
from .latent_map import LatentMap, MapMeta  # noqa: E402

__all__ = ["LSMError", "LatentMap", "MapMeta", "__version__"]
