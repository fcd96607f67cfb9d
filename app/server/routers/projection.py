"""The embedding projector: a 2D projection of the tab's main map, its query scores, a voxel's place, a selection.

GETs only read (the projection is computed on first request and cached, shared by every tab);
the selection is a POST (it changes the tab's 3D view). The projection and the scores (lists of
20k numbers) are answered as JSONResponse of the service's JSON-ready dicts: FastAPI's own
encoder walks every number in Python first, a few times the work of the scores themselves.
"""

from __future__ import annotations

from typing import Annotated, Literal, Optional
from urllib.parse import quote

from fastapi import APIRouter, Query, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from backend.projection import DEFAULT_SIZE, METHODS

from app.services import projection as P

from ..deps import MutableDep, ServicesDep, ShownDep

router = APIRouter(prefix="/api", tags=["projection"])

Method = Annotated[Literal[METHODS], Query(description="pca (default), or umap when umap-learn is installed")]
Seed = Annotated[int, Query(ge=0, lt=2**32, description="seed of the voxel subsample")]
Size = Annotated[int, Query(ge=2, le=P.MAX_SIZE, description="voxels in the subsample")]


class ProjectionSelectionRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    polygon: Optional[list[tuple[float, float]]] = Field(
        None, max_length=P.MAX_VERTICES, description="a region of the projection plane: [x, y] vertices (lasso or box)")
    rows: Optional[list[Annotated[int, Field(ge=0)]]] = Field(None, description="or the map rows to select")
    every_voxel: bool = Field(True, description="a region selects every voxel of the map inside it (PCA places them "
                                                "all), not only the subsample's")
    method: Literal[METHODS] = "pca"
    seed: int = Field(0, ge=0, lt=2**32)
    size: int = Field(DEFAULT_SIZE, ge=2, le=P.MAX_SIZE)


@router.get("/projection", summary="The main map's voxel features projected to 2D (a seeded subsample; cached)")
def projection(session: ShownDep, services: ServicesDep, method: Method = "pca", seed: Seed = 0,
               size: Size = DEFAULT_SIZE) -> JSONResponse:
    return JSONResponse(P.view(services.projections, session, method=method, seed=seed, size=size))


@router.get("/projection/scores", summary="The current query's cosine scores and mask on the projection's subsample")
def projection_scores(session: ShownDep, services: ServicesDep, method: Method = "pca", seed: Seed = 0,
                      size: Size = DEFAULT_SIZE,
                      after: Annotated[Optional[int], Query(ge=0, description=(
                          "the token of the result the page shows: wait (up to a minute) for the next one, "
                          "e.g. of the query being sent; 0 = no result yet"))] = None) -> JSONResponse:
    return JSONResponse(P.scores(services.projections, session, method=method, seed=seed, size=size, after=after))


@router.get("/projection/coordinates", response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}},
                             "description": "every voxel's (x, y) in map row order, little-endian float32"}},
            summary="Every voxel of the main map placed in the projection (PCA; fetched once, so a pick needs no request)")
def projection_coordinates(session: ShownDep, services: ServicesDep, method: Method = "pca", seed: Seed = 0,
                           size: Size = DEFAULT_SIZE) -> Response:
    map_id, xy = P.coordinates(services.projections, session, method=method, seed=seed, size=size)
    return Response(xy.tobytes(), media_type="application/octet-stream",
                    headers={"X-LSM-Map": quote(map_id, safe=""), "X-LSM-Voxels": str(len(xy))})


@router.get("/projection/point", summary="Where one voxel of the main map (e.g. the picked one) lies in the projection")
def projection_point(session: ShownDep, services: ServicesDep, map_id: str, row: Annotated[int, Query(ge=0)],
                     method: Method = "pca", seed: Seed = 0, size: Size = DEFAULT_SIZE) -> dict:
    return P.locate(services.projections, session, map_id, row, method=method, seed=seed, size=size)


@router.post("/projection/selection",
             summary="Select the voxels in a region of the projection (or by row): drawn in the selection colour in 3D")
def projection_selection(req: ProjectionSelectionRequest, session: MutableDep, services: ServicesDep) -> dict:
    return P.select(services.projections, session,
                    polygon=[list(v) for v in req.polygon] if req.polygon is not None else None, rows=req.rows,
                    every_voxel=req.every_voxel, method=req.method, seed=req.seed, size=req.size)
