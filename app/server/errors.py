"""Every failure becomes a JSON body ``{"error": message, "field": name}`` with a 4xx status.

No body carries an absolute path (an LSMError's path is shown as its file name) and no 5xx body
carries exception text (an unexpected exception is logged, its body says only "internal error";
LSMError messages are written for users and kept, e.g. the 503 "encoder still loading") (issue 12 §4).
"""

from __future__ import annotations

import logging
from pathlib import PurePath

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from backend.errors import LSMError

log = logging.getLogger("lsm.server")


def _body(message: str, field: str | None = None, status: int = 400) -> JSONResponse:
    return JSONResponse({"error": message, "field": field}, status_code=status)


def install(app: FastAPI) -> None:
    @app.exception_handler(LSMError)
    async def lsm_error(request: Request, exc: LSMError):
        status = exc.status if 400 <= int(exc.status) < 600 else 400
        message = str(exc)
        if exc.path:  # no absolute paths in responses: the file name is enough for the page
            message = message.replace(exc.path, PurePath(exc.path).name)
        return _body(message, exc.field, status)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        errs = exc.errors()
        parts, field = [], None
        for e in errs[:5]:
            loc = [x for x in e.get("loc", ()) if x not in ("body", "query", "path")]
            name = ".".join(str(x) for x in loc) or "request"
            field = field or (".".join(str(x) for x in loc if not isinstance(x, int)) or "request")
            parts.append(f"{name}: {e.get('msg', 'invalid')}")
        return _body("; ".join(parts) or "invalid request", field, 422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        msg = exc.detail if isinstance(exc.detail, str) else "error"
        if exc.status_code == 404 and msg == "Not Found":
            msg = f"not found: {request.url.path}"
        return _body(msg, None, exc.status_code)

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception):
        log.exception("unexpected error on %s", request.url.path)
        return _body("internal error (details in the server log)", None, 500)
