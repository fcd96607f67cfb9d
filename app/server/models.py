"""Pydantic request and response models: they are the API's documentation (/openapi.json, /docs)."""

from __future__ import annotations

from pathlib import PurePath
from typing import Annotated, Any, Literal, Optional

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, create_model

from backend.query import query_schema

from app.services.colouring import SCORE_RANGES
from app.services.exports import KINDS
from app.services.session import CUT_MODES
from app.viewer.colours import COLOUR_MODES

ColourBy = Literal[COLOUR_MODES]
Vec3 = list[float]


def file_name(value: str | None) -> str | None:
    """The last component of a path: responses never carry absolute paths (issue 12 §4)."""
    return PurePath(value).name if value else value


def eval_source(value: str | None) -> str | None:
    """``--eval /abs/dir`` shown as ``--eval dir``: no absolute paths in responses."""
    if value and value.startswith("--eval "):
        return "--eval " + PurePath(value[len("--eval "):]).name
    return value


FileName = Annotated[str, AfterValidator(file_name), Field(description="file name only (no folder)")]


class ErrorBody(BaseModel):
    error: str = Field(description="what is wrong and what was expected")
    field: Optional[str] = Field(None, description="the request field or file field at fault")


# ------------------------------------------------------------------------------------- maps
class MapInfo(BaseModel):
    id: str = Field(description="map id used in every other route (file name without .lsm.h5)")
    path: FileName
    name: str = Field(description="scene/method/cell size")
    title: str
    scene: str
    method: str = Field(description="mapping method that produced the features, e.g. vlmaps-sim")
    encoder: str = Field(description="encoder id the features were made with, e.g. minilm")
    cell_size: float = Field(description="voxel edge length in metres")
    n_voxels: int = Field(description="occupied voxels N")
    dim: int = Field(description="feature dimension D")
    dtype: str
    simulated: bool = Field(description="true for the procedurally simulated sample maps")
    has_labels: bool
    label_set: str


class MapsResponse(BaseModel):
    maps: list[MapInfo]
    main_id: str
    compare_id: Optional[str]
    errors: list[str] = Field(description="files that could not be read")


class Bounds(BaseModel):
    min: Vec3
    max: Vec3


class MapDetail(MapInfo):
    loaded: bool
    labels: dict[str, int] = Field(description="voxel count per ground-truth label")
    bounds: Bounds = Field(description="metric bounding box of the voxel centres (m)")
    origin: Vec3


class ViewRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    main_id: str = Field(description="map shown (left)")
    compare_id: Optional[str] = Field(None, description="second map shown beside it, same query and camera")


class CutRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    mode: Literal[CUT_MODES] = Field(description="auto: hide the ceiling (GT labels); none: show all; height: cut at z")
    z: Optional[float] = Field(None, description="mode=height: hide voxels above this world height (m)")


class CutState(BaseModel):
    mode: str
    z: Optional[float] = Field(description="world height (m) above which voxels are hidden; null: none hidden")
    z_min: Optional[float]
    z_max: Optional[float]
    auto_z: Optional[float] = Field(description="the cut that hides the ceiling, when the maps have ceiling labels")


class LabelEntry(BaseModel):
    id: int
    name: str
    readable: str
    color: str
    query: bool = Field(description="a real class (not void / unlabeled)")


class LabelsResponse(BaseModel):
    name: str
    labels: list[LabelEntry]
    templates: list[str]
    modes: list[str]


class StatusResponse(BaseModel):
    encoders: dict[str, str] = Field(description="encoder id -> loading | ready | error")
    encoder_errors: dict[str, str]
    ready: bool = Field(description="every needed encoder is loaded")
    maps_loaded: list[str]
    load_errors: list[str]
    viewer_clients: int
    uptime_s: float
    viewer_port: Optional[int] = None
    sessions: int = Field(0, description="live sessions (browser tabs)")


# ------------------------------------------------------------------------------------- query
def _field(opt: dict) -> tuple[Any, Any]:
    """(type, Field) of one option of ``backend.query.query_schema()``."""
    kind, default, desc = opt["type"], opt["default"], opt.get("help")
    if kind == "choice":
        return Literal[tuple(opt["choices"])], Field(default, description=desc)
    if kind == "bool":
        return bool, Field(default, description=desc)
    if kind == "float":
        return float, Field(default, description=desc, ge=opt.get("min"), le=opt.get("max"),
                            gt=opt.get("min_exclusive"))
    if kind == "texts":
        return list[str], Field(default_factory=lambda d=tuple(default): list(d), description=desc,
                                max_length=opt.get("max_items"))
    raise ValueError(f"option {opt['name']}: no request field for type {kind!r}")


def _group(name: str, options: list[dict], doc: str) -> type[BaseModel]:
    """A request model of the options whose schema names are ``<name>.*`` (nested in the body)."""
    fields = {o["name"].split(".", 1)[1]: _field(o) for o in options}
    return create_model(name, __config__=ConfigDict(extra="forbid"), __doc__=doc, **fields)


def query_request_model() -> type[BaseModel]:
    """``QueryRequest`` generated from ``backend.query.query_schema()``: one field per option (dotted
    names nested: ``postprocess.closing`` is ``postprocess: {closing}``), ``gt`` from the truth
    options, plus the text and the optional ``map_id``. Nothing here lists a mode or an option."""
    schema = query_schema()
    top: dict[str, Any] = {}
    groups: dict[str, list[dict]] = {}
    for o in schema["options"]:
        head, dot, _ = o["name"].partition(".")
        if dot:
            groups.setdefault(head, []).append(o)
        else:
            top[o["name"]] = _field(o)
    for head, opts in groups.items():
        model = _group(head.title().replace("_", "") + "Options", opts, f"the {head} options")
        top[head] = (model, Field(default_factory=model))
    truth = _group("GroundTruth", schema["truth"], "where the query's ground truth comes from")
    text = schema["text"]
    return create_model(
        "QueryRequest", __config__=ConfigDict(extra="forbid"),
        __doc__="A query: the text, its mode and options (backend.query.QueryParams), the ground truth.",
        text=(str, Field(max_length=text["max_length"], description=text["help"])),
        map_id=(Optional[str], Field(None, description="switch the main map first (default: the shown one)")),
        mode=(Literal[tuple(m["name"] for m in schema["modes"])],
              Field(schema["default_mode"], description="; ".join(f"{m['name']}: {m['help']}"
                                                                   for m in schema["modes"]))),
        gt=(truth, Field(default_factory=truth)), **top)


QueryRequest = query_request_model()


class Metrics(BaseModel):
    tp: int = Field(description="true positives (voxels)")
    fp: int
    fn: int
    tn: int
    precision: Optional[float] = Field(description="TP/(TP+FP); null when 0/0")
    recall: Optional[float] = Field(description="TP/(TP+FN); null when 0/0")
    f1: Optional[float] = Field(description="2TP/(2TP+FP+FN)")
    iou: Optional[float] = Field(description="TP/(TP+FP+FN)")


class SlotResult(BaseModel):
    map_id: str
    map: MapInfo
    n_voxels: int
    text: Optional[str] = None
    mode: Optional[str] = None
    n_matches: Optional[int] = Field(None, description="voxels in the query's mask")
    score_name: Optional[str] = None
    metrics: Optional[Metrics] = None
    gt_labels: Optional[list[str]] = None
    gt_note: Optional[str] = None
    warning: Optional[str] = Field(None, description="set when the mask covers more than half of the map")
    timing: dict[str, float] = Field(default_factory=dict)


class LegendItem(BaseModel):
    color: Optional[str]
    label: str
    count: Optional[int] = None


class Colorbar(BaseModel):
    min: float
    max: float
    range: Literal[SCORE_RANGES]
    label: str
    stops: list[str]


class Legend(BaseModel):
    colour_by: str = Field(description="colouring actually shown")
    requested: str = Field(description="colouring asked for")
    items: list[LegendItem]
    colorbar: Optional[Colorbar] = None
    note: Optional[str] = None
    seq: int = Field(0, description="number of the colour request now shown: of overlapping requests the "
                                    "latest wins, so an answer with a lower seq than one already seen is stale")
    points: Optional[dict[str, Any]] = Field(None, description="what the 3D view draws under the point budget: "
                                                      "budget, shown, total, overview (a subsample), detail")


class QueryResponse(BaseModel):
    main_id: str
    compare_id: Optional[str]
    colour_by: str
    query: Optional[dict[str, Any]] = Field(description="QueryParams.to_dict() plus gt (TruthParams.to_dict())")
    slots: list[SlotResult]
    legend: Optional[Legend] = None
    timing_ms: dict[str, Any] = Field(default_factory=dict,
                                      description="server time from request to colours queued for the viewer")


class ThresholdRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    value: float = Field(description="threshold mode: tau; relevancy mode: cut-off")


class ColourRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    colour_by: ColourBy
    score_range: Optional[Literal[SCORE_RANGES]] = Field(
        None, description="heat-map range: per query (1st-99th percentile) or fixed")
    fixed_range: Optional[tuple[float, float]] = None


class Histogram(BaseModel):
    edges: list[float]
    all: list[int]
    pos: Optional[list[int]] = Field(None, description="GT-positive evaluated voxels per bin")
    neg: Optional[list[int]] = Field(None, description="GT-negative evaluated voxels per bin")


class PRCurve(BaseModel):
    n_pos: int
    n_neg: int
    precision: list[float]
    recall: list[float]
    thresholds: list[float]
    ap: Optional[float] = Field(description="average precision, step-wise area (as scikit-learn)")
    best_threshold: Optional[float] = Field(description="F1-optimal cosine threshold")
    best_f1: Optional[float]
    best_precision: Optional[float] = None
    best_recall: Optional[float] = None


class PanelsResponse(BaseModel):
    map_id: str
    text: str
    mode: str
    score_name: str
    otsu: Optional[float] = Field(description="Otsu's threshold on the cosine-score histogram")
    hist: Histogram
    pr: Optional[PRCurve] = None
    current: Optional[dict[str, Optional[float]]] = None
    otsu_point: Optional[Metrics] = None


class ClassRow(BaseModel):
    label: str
    label_id: int
    color: str
    n_true: int = Field(description="GT voxels of the label")
    n_pred: int = Field(description="voxels in the mask")
    tp: int
    fp: int
    fn: int
    tn: int
    precision: Optional[float]
    recall: Optional[float]
    f1: Optional[float]
    iou: Optional[float]
    ap: Optional[float] = Field(description="average precision of the cosine score")
    best_f1: Optional[float] = Field(description="F1 at the F1-optimal cosine threshold (oracle)")
    best_threshold: Optional[float]
    otsu_threshold: Optional[float] = None
    otsu_f1: Optional[float] = Field(None, description="F1 at Otsu's threshold of the cosine score")


class JobStatus(BaseModel):
    name: Optional[str] = None
    status: str = Field(description="idle | running | done | error")
    progress: float = 0.0
    message: Optional[str] = ""
    error: Optional[str] = None
    elapsed_s: float = 0.0


class ClassesResponse(JobStatus):
    map_id: Optional[str] = None
    mode: Optional[str] = None
    rows: Optional[list[ClassRow]] = None


# ------------------------------------------------------------------------------------- viewer
class CameraRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    preset: Optional[Literal["top", "oblique", "reset"]] = None
    position: Optional[tuple[float, float, float]] = None
    look_at: Optional[tuple[float, float, float]] = None
    up: Optional[tuple[float, float, float]] = None


class CameraResponse(BaseModel):
    position: Vec3
    look_at: Vec3
    up: Vec3
    fov: Optional[float] = None
    aspect: Optional[float] = None
    width: Optional[int] = None
    height: Optional[int] = None


class NearestLabel(BaseModel):
    label: str
    similarity: float = Field(description="cosine similarity of the voxel feature with the label's text embedding")


class VoxelInfo(BaseModel):
    map_id: str
    row: int
    index: list[int] = Field(description="integer grid index (x, y, z)")
    position: Vec3 = Field(description="metric voxel centre (m)")
    feature_norm: float
    label: Optional[str] = None
    label_id: Optional[int] = None
    label_color: Optional[str] = None
    instance: Optional[int] = None
    instance_size: Optional[int] = None
    rgb: Optional[str] = None
    nearest_labels: Optional[list[NearestLabel]] = None
    similarity: Optional[float] = Field(None, description="cosine similarity to the current query")
    score: Optional[float] = None
    score_name: Optional[str] = None
    match: Optional[bool] = None
    gt_positive: Optional[bool] = None
    query: Optional[str] = None
    hit: Optional[bool] = None


class PickRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    ray_origin: tuple[float, float, float]
    ray_direction: tuple[float, float, float]


class PickResponse(BaseModel):
    hit: bool
    voxel: Optional[VoxelInfo] = None


class CameraSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov: float = Field(1.309, gt=0.01, lt=3.1, description="vertical field of view, radians")
    aspect: float = Field(1.0, gt=0.01, lt=100, description="image width / height")


class SelectionRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    screen_min: tuple[float, float] = Field(description="rectangle corner in [0,1] image coordinates")
    screen_max: tuple[float, float]
    camera: Optional[CameraSpec] = Field(None, description="the camera the rectangle was drawn in "
                                                           "(default: the browser's current camera)")


class SelectionLabel(BaseModel):
    label: str
    color: str
    count: int


class SelectionMap(BaseModel):
    map_id: Optional[str]
    name: str
    n_selected: int
    n_matches: Optional[int] = None
    metrics: Optional[Metrics] = None
    labels: Optional[list[SelectionLabel]] = None


class SelectionResponse(BaseModel):
    screen_min: list[float] = Field(description="the screen rectangle of a box selection (empty: not one)")
    screen_max: list[float]
    source: Optional[str] = Field(None, description="'projection' for a selection made in the embedding projector")
    n_selected: int
    maps: list[SelectionMap]


# ------------------------------------------------------------------------------------- eval / export
class EvalResponse(JobStatus):
    source: Annotated[Optional[str], AfterValidator(eval_source)] = Field(
        None, description="where the result comes from: --eval DIR (its name only), cache, or computed")
    out_dir: Annotated[Optional[str], AfterValidator(file_name)] = Field(
        None, description="the folder of the `lsm eval` output (its name only: the per-user cache folder <user cache>/lsm-inspector/eval/NAME)")
    figures: Optional[dict[str, Any]] = Field(None, description="plotly figure JSON per panel")
    summary: Optional[dict[str, Any]] = None


class ExportRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal[KINDS]
    name: Optional[str] = Field(None, description="file name stem: letters, digits, '.', '_', '-'")
    width: Optional[int] = Field(None, ge=64, le=4096)
    height: Optional[int] = Field(None, ge=64, le=4096)
    overwrite: bool = Field(False, description="replace a file of the same name (otherwise 409)")
    scale: Literal[1, 2, 4] = Field(1, description="PNG: pixels per view pixel")
    transparent: bool = Field(False, description="PNG: alpha 0 where no voxel is drawn")


class ExportResponse(BaseModel):
    kind: str
    path: FileName = Field(description="the file written, in the server's export folder (name only)")
    bytes: int


# ------------------------------------------------------------------------------------- sessions
class SchemaResponse(BaseModel):
    query: dict[str, Any] = Field(description="backend.query.query_schema(): modes, options, ground-truth options")
    colour_modes: list[str]
    cut_modes: list[str]
    palette: dict[str, str] = Field(description="named colours (hex) of app/viewer/colours.py: match, non_match, "
                                                "tp, fp, fn, tn, ...; the page, viewer, PLY and figures share them")


class SessionState(BaseModel):
    id: str
    main_id: str
    compare_id: Optional[str]
    query: Optional[dict[str, Any]] = Field(description="QueryParams.to_dict() of the current query, null before one")
    gt: dict[str, Any] = Field(description="TruthParams.to_dict()")
    colour_by: str
    score_range: str
    fixed_range: list[float]
    colour_seq: int
    cut: CutState
    camera: Optional[dict[str, Any]]
    following: Optional[str] = Field(description="the session this tab follows (read-only), or null")
    followers: int
    viewer_clients: int


class SessionEntry(BaseModel):
    id: str
    label: str = Field(description="query text and main map")
    viewer_clients: int
    idle_s: float
    following: Optional[str] = None


class SessionsResponse(BaseModel):
    sessions: list[SessionEntry]


class FollowRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    presenter: Optional[str] = Field(description="session id to follow (read-only mirror), or null to stop")
