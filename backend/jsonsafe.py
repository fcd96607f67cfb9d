"""JSON-safe values: the one converter used by result files, the CLI and the server."""

from __future__ import annotations

import math

import numpy as np


def clean(x):
    """NaN/Inf -> None, numpy scalars and arrays -> Python, dict keys -> str, recursively."""
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return clean(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
