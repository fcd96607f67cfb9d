"""Progress bars for long backend work (the backend takes a ``progress(fraction, message)`` callback)."""

from __future__ import annotations

import contextlib
import sys
from typing import Callable, Iterator

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


@contextlib.contextmanager
def progress_bar(title: str, *, enabled: bool | None = None) -> Iterator[Callable[[float, str], None]]:
    """Yield a ``progress(fraction, message)`` callback that draws a bar on stderr."""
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
