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

    ``vlmaps-sim`` imitates image-based fusion (VLMaps with LSeg): per-pixel features back-projected
    and averaged per voxel, so object boundaries bleed into their neighbours, every voxel carries some
    room context and view-dependent bias, and the noise of a voxel falls with the number of pixels
    that observed it. ``openscene-sim`` imitates 3D-aware fusion (OpenScene): sharper boundaries and
    less noise at its native 0.02 m, degrading as the cell size moves away from it.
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
        "reaches", _pm(0.05, 0.012), "method")
    bleed_mix: dict[str, float] = _doc(
        "weight of the blurred (bled) object mixture against the voxel's own surface mixture",
        _pm(0.6, 0.4), "method")
    room_weight: dict[str, float] = _doc(
        "weight of the room-context term, the embedding of the room phrase (\"a kitchen\")",
        _pm(0.3, 0.12), "method")
    view_weight: dict[str, float] = _doc(
        "weight of the low-frequency view-dependent noise: random Fourier features of the voxel position "
        "times random directions, smooth in space", _pm(0.45, 0.2), "method")
    view_length_m: dict[str, float] = _doc(
        "length scale of the view-dependent noise (the random frequencies have standard deviation 1/length)",
        _pm(0.8, 1.2), "method")
    view_terms: int = _doc("number of random Fourier terms of the view-dependent noise and of the coverage "
                           "field", 24, "method")
    voxel_noise: dict[str, float] = _doc(
        "standard deviation (relative to a unit caption embedding) of one observation's noise",
        _pm(1.6, 0.5), "method")
    noise_obs_exponent: dict[str, float] = _doc(
        "a voxel's noise is voxel_noise / n_obs^exponent: 0.5 when the noise of independent views averages "
        "out (image fusion), 0 when it comes from one network prediction per point (3D-aware fusion)",
        _pm(0.5, 0.0), "method")
    semantic_share: dict[str, float] = _doc(
        "share of the noise variance that lies in the span of the caption vocabulary (semantic confusion, "
        "e.g. a chair that looks a bit like a stool); the rest is isotropic", _pm(0.6, 0.6), "method")
    semantic_rank: int = _doc("rank of the caption-vocabulary subspace used for semantic noise", 32, "method")
    iso_rank: int = _doc("dimension of the random orthonormal subspace the isotropic noise is drawn in", 64,
                         "method")
    native_cell_m: dict[str, float] = _doc(
        "cell size at which the method is at its best", _pm(0.05, 0.02), "method")
    scale_sensitivity: dict[str, float] = _doc(
        "scale sensitivity: deg = scale_sensitivity x |log10(cell / native_cell_m)|^scale_exponent; "
        "bleed_sigma_m, view_weight and voxel_noise are multiplied by (1 + deg)", _pm(0.0, 2.0), "method")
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
