"""Every constant of the simulated sample maps, in one documented dataclass.

``SimParams`` holds the house layout knobs, the voxelisation knob and the parameters of the two
simulated mapping methods. A per-method parameter is a mapping ``{"vlmaps-sim": v, "openscene-sim": v}``.
:func:`params_table` renders the fields as the Markdown table that sample_maps/README.md carries
(a test keeps the two in sync).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

METHODS = ("vlmaps-sim", "openscene-sim")


def _doc(text: str, default: Any, group: str) -> Any:
    if isinstance(default, dict):
        return field(default_factory=lambda d=default: dict(d), metadata={"doc": text, "group": group})
    return field(default=default, metadata={"doc": text, "group": group})


def _pm(vl: float, os_: float) -> dict[str, float]:
    return {"vlmaps-sim": vl, "openscene-sim": os_}


@dataclass(frozen=True)
class SimParams:
    """Parameters of the simulated houses and of the two simulated mapping methods.

    ``vlmaps-sim`` imitates image-based fusion (VLMaps with LSeg): per-pixel features of a classifier
    over label names (with a catch-all "other") back-projected and averaged per voxel, so object
    boundaries bleed into their neighbours, every voxel takes on some of its surroundings, its room and a
    view-dependent drift that grows with the object's size, look-alikes are confused, and the noise of a
    voxel falls with the number of pixels that observed it. ``openscene-sim`` imitates 3D-aware fusion
    (OpenScene): features that keep an object's kind rather than its colour, sharper boundaries and less
    noise at its native 0.02 m, degrading as the cell size moves away from it. sample_maps/README.md says
    which finding of the paper each parameter is there for.
    """

    # ---------------------------------------------------------------- house layout
    house_width_m: tuple[float, float] = _doc(
        "range of the house's outer width (x); rooms tile the rectangle", (9.0, 9.8), "house")
    house_depth_m: tuple[float, float] = _doc(
        "range of the house's outer depth (y)", (6.8, 7.2), "house")
    min_floor_area_m2: float = _doc("a multi-room house is re-drawn until its floor area reaches this", 60.0,
                                    "house")
    front_depth_frac: tuple[float, float] = _doc(
        "depth of the front row (living room, kitchen) as a fraction of the house depth", (0.53, 0.58), "house")
    living_width_frac: tuple[float, float] = _doc(
        "width of the living room as a fraction of the house width", (0.55, 0.6), "house")
    back_width_frac: tuple[float, float, float] = _doc(
        "relative widths of the back row rooms (bedroom, bathroom, office) before jitter", (0.4, 0.24, 0.36),
        "house")
    one_room_size_m: tuple[float, float] = _doc("width and depth of the one-room house (a living room)",
                                                (4.6, 4.0), "house")
    ceiling_height_m: float = _doc("floor-to-ceiling height", 2.4, "house")
    door_width_m: float = _doc("width of a door opening", 0.86, "house")
    door_height_m: float = _doc("height of a door opening", 2.05, "house")
    door_open_prob: float = _doc("probability that an inner door stands open (leaf at 90 degrees)", 0.5,
                                 "house")
    window_width_m: tuple[float, float] = _doc("range of window widths (bathroom: 0.6 m)", (1.0, 1.5), "house")
    window_sill_m: float = _doc("window sill height (bathroom: 1.4 m)", 0.9, "house")
    window_height_m: float = _doc("window height (bathroom: 0.6 m)", 1.2, "house")
    optional_prob: float = _doc("probability of each optional item (fireplace, bench, exercise bike, ...)",
                                0.5, "house")
    plane_tile_m: float = _doc("floors, ceilings and walls are tessellated into squares of this size "
                               "before voxelisation", 0.4, "house")

    # ---------------------------------------------------------------- voxelisation
    sample_spacing_frac: float = _doc(
        "every triangle is sampled in rows parallel to its longest edge, samples and rows at most this fraction "
        "of the cell size apart; a sample marks its voxel occupied, so each surface becomes a 26-connected "
        "shell about one voxel thick", 0.5, "voxels")
    visible_only: bool = _doc(
        "keep only voxels with one of their 26 neighbours in the air reachable from the rooms (what a camera "
        "could see); drops the hidden insides of composed primitives", True, "voxels")
    rgb_noise: float = _doc("standard deviation of the per-voxel colour noise (0-255 units) added to the object "
                            "colour and its surface pattern", 4.0, "voxels")

    # ---------------------------------------------------------------- simulated mapping methods
    norm_scale: dict[str, float] = _doc(
        "feature norm of a single clean observation (LSeg pixel features have norm about 14.3)",
        _pm(14.3, 30.0), "method")
    alpha_min: dict[str, float] = _doc(
        "per-observation confidence alpha is uniform in [alpha_min, 1]; a voxel stores the running mean of "
        "alpha-weighted features, so its norm is norm_scale x mean(alpha) x agreement of its observations",
        _pm(0.1, 0.6), "method")
    obs_per_m2: dict[str, float] = _doc(
        "observations (back-projected pixels or points) per square metre of surface; a voxel gets "
        "1 + Poisson(obs_per_m2 x its surface area x coverage) of them", _pm(4000.0, 4000.0), "method")
    coverage_min: dict[str, float] = _doc(
        "the coverage of the camera trajectory is a smooth random field in [coverage_min, 1]",
        _pm(0.25, 0.25), "method")
    ceiling_coverage: dict[str, float] = _doc(
        "coverage factor of ceiling voxels (cameras rarely look up)", _pm(0.3, 0.3), "method")
    bleed_sigma_m: dict[str, float] = _doc(
        "boundary mixing: each object's surface area is blurred with a Gaussian of this standard deviation "
        "(metres); a voxel's object term is the area-weighted mean caption embedding of what the blur "
        "reaches", _pm(0.08, 0.012), "method")
    bleed_mix: dict[str, float] = _doc(
        "weight of the blurred (bled) object mixture against the voxel's own surface mixture",
        _pm(0.6, 0.4), "method")
    room_weight: dict[str, float] = _doc(
        "weight of the room-context term, the embedding of the room phrase (\"a kitchen\")",
        _pm(0.3, 0.06), "method")
    view_weight: dict[str, float] = _doc(
        "weight of the low-frequency view-dependent noise: random Fourier features of the voxel position "
        "times random directions, smooth in space", _pm(3.4, 0.08), "method")
    view_length_m: dict[str, float] = _doc(
        "length scale of the view-dependent noise (the random frequencies have standard deviation 1/length)",
        _pm(0.8, 1.2), "method")
    view_extent_m: dict[str, float] = _doc(
        "the view-dependent drift of an object grows with its size: an object whose visible surface is A m2 "
        "drifts by view_weight x min(1, sqrt(A) / view_extent_m) (image-based features: a small object is seen "
        "whole and alike in every image, a floor or a wall piecewise in images of different content); 0: every "
        "object drifts by view_weight", _pm(2.5, 0), "method")
    view_semantic_share: dict[str, float] = _doc(
        "share of the view-dependent drift that lies in the span of the caption vocabulary; the rest is "
        "appearance (lighting, viewpoint, blur) that no text describes: it lies in the text encoder's null "
        "space (orthogonal to the modality gap), so it spreads the embeddings and lowers their cosines with "
        "every text alike but never makes one text win over another", _pm(0.015, 0.6), "method")
    view_terms: int = _doc("number of random Fourier terms of the view-dependent noise and of the coverage "
                           "field", 24, "method")
    voxel_noise: dict[str, float] = _doc(
        "standard deviation (relative to a unit caption embedding) of one observation's noise",
        _pm(2.2, 0.15), "method")
    noise_obs_exponent: dict[str, float] = _doc(
        "a voxel's noise is voxel_noise / n_obs^exponent: 0.5 when the noise of independent views averages "
        "out (image fusion), 0 when it comes from one network prediction per point (3D-aware fusion)",
        _pm(0.5, 0.0), "method")
    semantic_share: dict[str, float] = _doc(
        "share of the noise variance that lies in the span of the caption vocabulary (semantic confusion, "
        "e.g. a chair that looks a bit like a stool); the rest is isotropic", _pm(0.4, 0.6), "method")
    semantic_rank: int = _doc("rank of the caption-vocabulary subspace used for semantic noise", 32, "method")
    iso_rank: int = _doc("dimension of the random orthonormal subspace the isotropic noise is drawn in", 64,
                         "method")
    prototype_weight: dict[str, float] = _doc(
        "share of an object's embedding that is the prototype of its kind (the mean embedding of every style "
        "of its group) instead of its own caption: a 3D network distilled over many scenes learns what a "
        "kind of object looks like in shape and loses much of its colour and material; image features keep "
        "them", _pm(0, 0.4), "method")
    confusion: dict[str, float] = _doc(
        "whole-object confusion: each object's embedding is mixed with that of the most similar caption of "
        "another category (an armchair partly taken for a sofa) with a share drawn uniformly in "
        "[0, confusion] per object; a 2D segmenter sees an object in isolation from a few views and confuses "
        "look-alikes, a 3D network sees its shape", _pm(0.3, 0.17), "method")
    name_weight: dict[str, float] = _doc(
        "share of an object's embedding that is the embedding of its category name in a closed training "
        "vocabulary (the style group: \"coffee table\", \"wardrobe\", \"tiled floor\") instead of its caption: "
        "LSeg is trained as a classifier whose weights are the text embeddings of its label names, so its "
        "pixel features gather around those names; OpenSeg, OpenScene's teacher, learns from captions",
        _pm(0.75, 0), "method")
    affordance_weight: dict[str, float] = _doc(
        "share of an object's embedding that is the embedding of what it is for (its style group's phrase in "
        "catalogue.AFFORDANCES: \"a place to lie back and relax\", \"a place to eat meals at\"): OpenScene distils "
        "OpenSeg, which learnt from image captions that say what people do with things, so an affordance word "
        "no object caption contains (\"relax\") lights up sofas, armchairs, cushions and beds, and more; LSeg's "
        "closed label names carry no such phrase", _pm(0, 0.45), "method")
    context_weight: dict[str, float] = _doc(
        "share of a voxel's object term taken from its surroundings: the area-weighted mean caption embedding "
        "of everything within about context_sigma_m (image-based features see the whole image around a pixel, "
        "so a floor, wall or table top takes on the look of what stands on or near it, differently in every "
        "room; a 3D network sees geometry and separates objects)", _pm(0.2, 0.05), "method")
    context_sigma_m: float = _doc(
        "standard deviation (metres) of the Gaussian that gathers the surroundings of the context term",
        0.4, "method")
    context_grid_m: float = _doc(
        "cell of the coarse grid the context term is gathered on (trilinear splat and read-back; fixed in "
        "metres, so a house looks alike at every cell size)", 0.2, "method")
    background_weight: dict[str, float] = _doc(
        "weight of the catch-all direction, the embedding of background_text, in every observation: LSeg's "
        "label sets begin with the catch-all class \"other\", so its pixel features of anything lean towards "
        "that text and a query must be specific to beat it; OpenSeg (OpenScene's teacher) has no such class",
        _pm(0.83, 0.3), "method")
    background_text: str = _doc("text of the catch-all direction of background_weight", "other", "method")
    modality_gap: dict[str, float] = _doc(
        "weight of the modality gap, one fixed direction per method in the text encoder's null space (no text "
        "embedding has a component along it), in every observation: image-derived features sit apart "
        "from the text embeddings, so even a voxel of the queried object has a cosine of only about 0.3 with "
        "its text (CLIP-like) and a fixed threshold such as the dashboard's 0.25 keeps only the best matches; "
        "it scales every cosine of a voxel by the same factor, so no argmax (segmentation, VLMaps querying) "
        "changes", _pm(4.0, 2.6), "method")
    native_cell_m: dict[str, float] = _doc(
        "cell size at which the method is at its best", _pm(0.05, 0.02), "method")
    scale_sensitivity: dict[str, float] = _doc(
        "scale sensitivity: deg = scale_sensitivity x |log10(cell / native_cell_m)|^scale_exponent; "
        "bleed_sigma_m, view_weight, voxel_noise and confusion are multiplied by (1 + deg) (a 3D network "
        "trained at one voxel size sees unfamiliar geometry at another: noisier, more confused)", _pm(0, 2.5), "method")
    scale_exponent: float = _doc(
        "exponent of the scale sensitivity (2: mild near the native cell size, strong a decade away)", 2.0, "method")
    coverage_length_m: float = _doc("length scale of the coverage field", 1.5, "method")

    def get(self, name: str, method: str) -> float:
        """Value of a per-method parameter for ``method``."""
        v = getattr(self, name)
        return float(v[method]) if isinstance(v, dict) else float(v)

    def degradation(self, method: str, cell_size: float) -> float:
        """The scale-sensitivity factor deg of ``method`` at ``cell_size`` (0 at its native cell)."""
        dist = abs(math.log10(cell_size / self.get("native_cell_m", method)))
        return self.get("scale_sensitivity", method) * dist ** self.scale_exponent

    def to_dict(self) -> dict[str, Any]:
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = dict(v) if isinstance(v, dict) else (list(v) if isinstance(v, tuple) else v)
        return out


def _fmt(v: Any) -> str:
    if isinstance(v, tuple):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


GROUPS = (("house", "House layout"), ("voxels", "Voxelisation"), ("method", "Simulated mapping methods"))


def params_table(params: SimParams | None = None) -> str:
    """Markdown tables of every SimParams field with its value(s) and meaning, one table per group."""
    p = params or SimParams()
    out = []
    for group, title in GROUPS:
        fs = [f for f in fields(p) if f.metadata["group"] == group]
        out.append(f"#### {title}\n")
        if group == "method":
            out += ["| parameter | vlmaps-sim | openscene-sim | meaning |", "|---|---|---|---|"]
        else:
            out += ["| parameter | value | meaning |", "|---|---|---|"]
        for f in fs:
            v = getattr(p, f.name)
            doc = f.metadata["doc"].replace("|", "\\|")
            if group == "method":
                a, b = (_fmt(v["vlmaps-sim"]), _fmt(v["openscene-sim"])) if isinstance(v, dict) else (_fmt(v),) * 2
                out.append(f"| `{f.name}` | {a} | {b} | {doc} |")
            else:
                out.append(f"| `{f.name}` | {_fmt(v)} | {doc} |")
        out.append("")
    return "\n".join(out)
