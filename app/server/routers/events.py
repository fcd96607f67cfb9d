"""Server-sent events of a tab (EventSource cannot set headers: the session id is a query parameter)."""

from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse

from app.services.session import check_session_id

from ..deps import ServicesDep

router = APIRouter(prefix="/api", tags=["events"])

KEEP_ALIVE_S = 10.0


@router.get("/events", summary="Server-sent events: the tab's query, pick, selection, camera, job, follow; "
                               "global status and eval job")
async def events(request: Request, services: ServicesDep,
                 session: str | None = Query(None, description="the tab's session id (without: global events only)")):
    sid = check_session_id(session, field="session") if session is not None else None
    if sid is not None:
        services.sessions.get(sid)
    sub = services.bus.subscribe(sid)
    closing = getattr(request.app.state, "closing", lambda: False)

    async def stream():
        try:
            yield "retry: 1000\n\n"
            idle = 0.0
            while True:
                if closing() or await request.is_disconnected():
                    break
                try:
                    ev = await asyncio.wait_for(sub.queue.get(), timeout=0.5)
                except asyncio.TimeoutError:
                    idle += 0.5
                    if idle >= KEEP_ALIVE_S:
                        idle = 0.0
                        s = services.sessions.peek(sid)
                        if s is not None:
                            s.touch()
                        yield ": keep-alive\n\n"
                    continue
                yield f"event: {ev['type']}\ndata: {json.dumps(ev)}\n\n"
        finally:
            services.bus.unsubscribe(sub)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
