"""Pydantic request and response models: they are the API's documentation (/openapi.json, /docs)."""

from __future__ import annotations

from typing import Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field

Mode = Literal["threshold", "vlmaps", "segmentation", "relevancy"]
ColourBy = Literal["match", "score", "gt", "rgb", "confusion"]
Vec3 = list[float]


class ErrorBody(BaseModel):
    error: str = Field(description="what is wrong and what was expected")
    field: Optional[str] = Field(None, description="the request field or file field at fault")


# ------------------------------------------------------------------------------------- maps
class MapInfo(BaseModel):
    id: str = Field(description="map id used in every other route (file name without .lsm.h5)")
    path: str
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
    mode: Literal["auto", "none", "height"] = Field(description="auto: hide the ceiling (GT labels); none: show all")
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


# ------------------------------------------------------------------------------------- query
class PostProcessOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    where: Literal["3d", "topdown", "none"] = Field("3d", description="3D grid, 2D top-down (reference code), or off")
    closing: bool = Field(True, description="binary closing, 3 iterations, 6-connected cross")
    blur: bool = Field(True, description="Gaussian blur of the mask, sigma 0.8 voxels")
    threshold: bool = Field(True, description="blurred mask > 0.5")
    dilation: bool = Field(True, description="binary dilation, 1 iteration")


class GroundTruth(BaseModel):
    model_config = ConfigDict(extra="forbid")
    mode: Literal["auto", "labels", "none"] = Field(
        "auto", description="auto: the query's label when the text is a label name; labels: the given set; none")
    labels: list[str] = Field(default_factory=list, max_length=64, description="label names for mode=labels")
    include_void: bool = Field(False, description="count void/unlabeled voxels as negatives")


class QueryRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    text: str = Field(max_length=1000, description="the query, e.g. 'sofa' or 'place to sit'")
    map_id: Optional[str] = Field(None, description="switch the main map first (default: the shown one)")
    mode: Mode = "vlmaps"
    templates: Literal["none", "openscene", "vlmaps"] = "none"
    threshold: float = Field(0.25, description="threshold mode: cosine cut-off tau")
    negatives: Literal["other", "labels"] = Field("other", description="vlmaps mode: 'other' or every label + other")
    postprocess: PostProcessOptions = Field(default_factory=PostProcessOptions)
    relevancy_negatives: list[str] = Field(default_factory=lambda: ["object", "things", "stuff", "texture"],
                                           max_length=32, description="relevancy mode: canonical negatives")
    temperature: float = Field(0.1, gt=0, le=100, description="relevancy mode: softmax temperature T")
    cutoff: float = Field(0.5, description="relevancy mode: mask = relevancy >= cutoff")
    gt: GroundTruth = Field(default_factory=GroundTruth)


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
    timing: dict[str, float] = Field(default_factory=dict)


class LegendItem(BaseModel):
    color: Optional[str]
    label: str
    count: Optional[int] = None


class Colorbar(BaseModel):
    min: float
    max: float
    range: Literal["query", "fixed"]
    label: str
    stops: list[str]


class Legend(BaseModel):
    colour_by: str = Field(description="colouring actually shown")
    requested: str = Field(description="colouring asked for")
    items: list[LegendItem]
    colorbar: Optional[Colorbar] = None
    note: Optional[str] = None


class QueryResponse(BaseModel):
    main_id: str
    compare_id: Optional[str]
    colour_by: str
    query: Optional[dict[str, Any]]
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
    score_range: Optional[Literal["query", "fixed"]] = Field(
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
    screen_min: list[float]
    screen_max: list[float]
    n_selected: int
    maps: list[SelectionMap]


# ------------------------------------------------------------------------------------- eval / export
class EvalResponse(JobStatus):
    source: Optional[str] = Field(None, description="where the result comes from: --eval DIR, cache, or computed")
    out_dir: Optional[str] = None
    figures: Optional[dict[str, Any]] = Field(None, description="plotly figure JSON per panel")
    summary: Optional[dict[str, Any]] = None


class ExportRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal["png", "ply", "csv", "json"]
    name: Optional[str] = Field(None, description="file name stem: letters, digits, '.', '_', '-'")
    width: Optional[int] = Field(None, ge=64, le=4096)
    height: Optional[int] = Field(None, ge=64, le=4096)


class ExportResponse(BaseModel):
    kind: str
    path: str
    bytes: int
