"""Progress callbacks of long backend work: every long step takes one.

A ``Progress`` is ``progress(fraction, message)`` or None; returning ``False`` cancels the work,
which then raises :class:`backend.errors.Cancelled`. The CLI draws a bar (app/progress.py), the
server reports to the page.
"""

from __future__ import annotations

from typing import Callable

from .errors import Cancelled

Progress = Callable[[float, str], object] | None


def tick(progress: Progress, fraction: float, message: str = "") -> None:
    """Report ``fraction`` (clipped to [0, 1]); raise :class:`Cancelled` when the callback returns False."""
    if progress is not None and progress(min(1.0, max(0.0, float(fraction))), message) is False:
        raise Cancelled("cancelled")


def scaled(progress: Progress, lo: float, hi: float, prefix: str = "") -> Progress:
    """A callback that maps [0, 1] of a sub-task onto [lo, hi] of ``progress`` (None stays None)."""
    if progress is None:
        return None

    def sub(fraction: float, message: str = "") -> object:
        return progress(lo + (hi - lo) * min(1.0, max(0.0, float(fraction))),
                        f"{prefix}{message}" if prefix else message)

    return sub
