"""Maps, labels and the query schema: what every tab shares."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header

from backend.labels import template_sets
from backend.query import mode_names, query_schema

from app.services.maps import labels_payload
from app.services.session import CUT_MODES, check_session_id
from app.viewer import colours
from app.viewer.colours import COLOUR_MODES

import app.server.models as M
from ..deps import ServicesDep

router = APIRouter(prefix="/api", tags=["maps"])


@router.get("/status", response_model=M.StatusResponse, summary="Encoders, loaded maps, viewer clients, sessions")
def status(services: ServicesDep):
    return services.status()


@router.get("/maps", response_model=M.MapsResponse,
            summary="Every map the server was started with (main_id / compare_id: the tab's, with its header)")
def list_maps(services: ServicesDep, x_lsm_session: Annotated[str | None, Header()] = None):
    cat = services.catalogue
    main_id, compare_id = cat.first_id, None
    s = services.sessions.peek(check_session_id(x_lsm_session)) if x_lsm_session else None
    if s is not None:
        main_id, compare_id = s.main_id, s.compare_id
    return {"maps": [i.as_dict() for i in cat.infos.values()], "main_id": main_id, "compare_id": compare_id,
            "errors": list(cat.load_errors)}


@router.get("/maps/{map_id}", response_model=M.MapDetail, summary="One map: metadata, label counts, bounds")
def map_detail(map_id: str, services: ServicesDep):
    info = services.catalogue.info(map_id)
    m = services.catalogue.get(map_id)
    p = m.positions
    return {**info.as_dict(), "loaded": True, "labels": m.label_counts(),
            "bounds": {"min": p.min(axis=0).tolist(), "max": p.max(axis=0).tolist()},
            "origin": [float(v) for v in m.origin]}


@router.get("/labels", response_model=M.LabelsResponse, summary="The label set (names, colours), template sets, modes")
def labels(services: ServicesDep):
    first = services.catalogue.infos[services.catalogue.first_id]
    return {**labels_payload(first.header.label_set), "templates": list(template_sets()), "modes": list(mode_names())}


@router.get("/schema", response_model=M.SchemaResponse,
            summary="The query schema (modes, options, ground truth), colour modes and height-cut modes")
def schema():
    return {"query": query_schema(), "colour_modes": list(COLOUR_MODES), "cut_modes": list(CUT_MODES),
            "palette": colours.palette()}
