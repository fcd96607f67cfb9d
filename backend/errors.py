"""The one user-facing exception type of LSM Inspector."""

from __future__ import annotations

from pathlib import Path


class LSMError(Exception):
    """A problem with user input: a file, a field in it, an option or a query.

    The message always names what is wrong and what was expected, e.g.
    ``features.h5df: dataset 'grid_feat': expected float32 (N, D), got int64 (3,)``.
    The CLI turns it into exit code 2, the server into a 4xx JSON body.
    """

    def __init__(self, message: str, *, path: str | Path | None = None, field: str | None = None,
                 status: int = 400):
        self.path = str(path) if path is not None else None
        self.field = field
        self.status = status
        self.detail = message
        prefix = []
        if self.path:
            prefix.append(self.path)
        if field:
            prefix.append(field)
        full = (": ".join(prefix) + ": " + message) if prefix else message
        super().__init__(full)

    @property
    def message(self) -> str:
        return str(self)


class Cancelled(LSMError):
    """Long work was cancelled by its progress callback (returns False / raises)."""

    def __init__(self, message: str = "cancelled"):
        super().__init__(message, status=499)
