"""Progress bars for long backend work (the backend takes a :data:`backend.progress.Progress` callback)."""

from __future__ import annotations

import contextlib
import sys
from typing import Iterator

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from backend.progress import Progress as ProgressCallback


@contextlib.contextmanager
def progress_bar(title: str, *, enabled: bool | None = None) -> Iterator[ProgressCallback]:
    """Yield a ``progress(fraction, message)`` callback that draws a bar on stderr (a no-op when
    ``enabled`` is False, or None and stderr is not a terminal)."""
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        yield lambda fraction, message="": None
        return
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.percentage:>5.1f}%"),
                  TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[msg]}"),
                  transient=False) as bar:
        task = bar.add_task(title, total=1.0, msg="")

        def update(fraction: float, message: str = "") -> None:
            bar.update(task, completed=max(0.0, min(1.0, float(fraction))), msg=message)

        yield update
        bar.update(task, completed=1.0)
