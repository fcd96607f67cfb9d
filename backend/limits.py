"""The memory budget a reader may spend on one file (issue 12 §2): env ``LSM_MEMORY_BUDGET``.

Below :mod:`backend.io` and :mod:`backend.encoders` (both check declared sizes against it), so it
depends on nothing but :mod:`backend.errors`.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import LSMError

DEFAULT_BUDGET = 8 << 30


def memory_budget() -> int:
    """Bytes a reader may allocate for one file: env ``LSM_MEMORY_BUDGET`` (an integer), default 8 GiB."""
    raw = os.environ.get("LSM_MEMORY_BUDGET", "").strip()
    if not raw:
        return DEFAULT_BUDGET
    try:
        v = int(float(raw))
    except ValueError:
        raise LSMError(f"expected a number of bytes, got {raw!r}", field="LSM_MEMORY_BUDGET") from None
    if v <= 0:
        raise LSMError(f"expected a positive number of bytes, got {raw!r}", field="LSM_MEMORY_BUDGET")
    return v


def _gib(n: int | float) -> str:
    return f"{n / (1 << 30):.3g} GiB" if n >= (1 << 26) else f"{int(n)} bytes"


def check_budget(nbytes: int | float, *, path: str | Path | None, field: str | None, what: str) -> None:
    """Refuse ``what`` if it needs more than :func:`memory_budget` bytes."""
    budget = memory_budget()
    if nbytes > budget:
        raise LSMError(f"{what} needs {_gib(nbytes)}, more than the memory budget of {_gib(budget)} "
                       f"(set LSM_MEMORY_BUDGET to raise it)", path=path, field=field)
