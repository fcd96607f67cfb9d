"""Procedural, seeded houses: rooms, walls with door and window openings, and furnished rooms.

A multi-room house is a rectangle of at least ``min_floor_area_m2`` split into a front row (living
room, kitchen) and a back row (bedroom, bathroom, office in a seeded order), mirrored at random.
Walls are zero-thickness planes with door and window openings; every room has a floor and a ceiling
and is furnished by its own routine that puts things where they belong (a sofa against a wall with
cushions on it and a coffee table in front, a kitchen counter run with a sink over base cabinets,
a bed with pillows and bedside cabinets, a bathroom with toilet, washbasin, mirror and towel, ...).

Geometry is trimesh primitives (boxes, cylinders, ellipsoids, cones, tessellated planes) composed
per object; every object carries an mpcat40 label, an instance id, a style (caption, colour,
pattern) and the rooms it belongs to. Nothing here depends on the cell size: voxelisation happens
later (``voxelise.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from ..labels import mpcat40
from .catalogue import PRIORITY, ROOM_CAPTIONS, ROOM_NAMES, STYLES, RGB, Style, label_of_group
from .geometry import (Frame, box, cone, cyl, cyl_x, cyl_y, ellipsoid, grid_surface, rects_overlap,
                       tiled_rect)
from .params import SimParams

SIDES = ("S", "E", "N", "W")
OPPOSITE = {"S": "N", "N": "S", "E": "W", "W": "E"}
METAL: RGB = (70, 70, 74)
WOOD: RGB = (130, 92, 58)
TERRACOTTA: RGB = (176, 96, 60)


# ====================================================================== data model
@dataclass
class SceneObject:
    """One placed object: geometry parts with colours, ground truth and appearance."""

    instance: int
    group: str  # style group, e.g. "office_chair" (its mpcat40 label is ``label``)
    label: int  # mpcat40 id
    style: Style
    parts: list[tuple[trimesh.Trimesh, RGB]]
    rooms: tuple[int, ...]  # indices of the rooms it belongs to (two for an inner wall)
    priority: int

    @property
    def caption(self) -> str:
        return self.style.caption

    @property
    def label_name(self) -> str:
        return mpcat40().names[self.label]

    @property
    def area(self) -> float:
        return float(sum(m.area for m, _ in self.parts))

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.util.concatenate([m for m, _ in self.parts])

    def bounds(self) -> np.ndarray:
        return np.array([np.vstack([m.bounds for m, _ in self.parts]).min(0),
                         np.vstack([m.bounds for m, _ in self.parts]).max(0)])


@dataclass
class Room:
    index: int
    kind: str  # living, kitchen, bedroom, bathroom, office
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def name(self) -> str:
        return ROOM_NAMES[self.kind]

    @property
    def caption(self) -> str:
        return ROOM_CAPTIONS[self.kind]

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)

    def side(self, s: str) -> tuple[Frame, float]:
        """Frame of wall side ``s`` (local x along the wall, local y into the room) and its length."""
        if s == "S":
            return Frame(0, self.x0, self.y0), self.x1 - self.x0
        if s == "E":
            return Frame(90, self.x1, self.y0), self.y1 - self.y0
        if s == "N":
            return Frame(180, self.x1, self.y1), self.x1 - self.x0
        return Frame(270, self.x0, self.y1), self.y1 - self.y0


@dataclass
class Wall:
    """A straight wall segment: at constant ``axis`` coordinate ``c``, spanning [lo, hi] along the other."""

    axis: str  # "y": the wall lies at y = c and runs along x; "x": at x = c, runs along y
    c: float
    lo: float
    hi: float
    rooms: tuple[int, ...]
    openings: list[tuple[float, float, float, float, str]] = field(default_factory=list)  # (a0, a1, z0, z1, kind)

    @property
    def length(self) -> float:
        return self.hi - self.lo

    @property
    def exterior(self) -> bool:
        return len(self.rooms) == 1


@dataclass
class House:
    """A procedural house: rooms, wall segments and placed objects (instance ids 1..K)."""

    name: str
    seed: int
    kind: str
    width: float
    depth: float
    height: float
    rooms: list[Room]
    walls: list[Wall]
    objects: list[SceneObject]
    cache: dict[Any, Any] = field(default_factory=dict, repr=False)  # voxelisations per cell size

    @property
    def floor_area(self) -> float:
        return float(sum(r.area for r in self.rooms))

    def categories(self) -> set[str]:
        """mpcat40 names of the placed objects."""
        return {o.label_name for o in self.objects}

    def summary(self) -> dict[str, Any]:
        return {
            "name": self.name, "seed": self.seed, "kind": self.kind,
            "size_m": [self.width, self.depth, self.height], "floor_area_m2": round(self.floor_area, 2),
            "rooms": [{"kind": r.kind, "bounds": [r.x0, r.y0, r.x1, r.y1]} for r in self.rooms],
            "n_objects": len(self.objects), "categories": sorted(self.categories()),
        }

    def object_table(self) -> list[list[Any]]:
        """[instance, mpcat40 label, caption, room kinds] per object (stored in the map's meta)."""
        return [[o.instance, o.label_name, o.caption, [self.rooms[r].kind for r in o.rooms]]
                for o in self.objects]


# ====================================================================== building state
class _RoomState:
    """What is already placed in a room: floor footprints, wall occupancy, no-go zones."""

    def __init__(self, room: Room, walls: list[Wall], sill: float, height: float) -> None:
        self.room = room
        self.frames = {s: room.side(s) for s in SIDES}
        self.wall_occ: dict[str, list[tuple[float, float, float, float]]] = {s: [] for s in SIDES}
        self.placed: list[tuple[tuple[float, float, float, float], float]] = []  # (rect, height)
        self.forbid: list[tuple[float, float, float, float]] = []  # door swing zones
        self.window_zones: list[tuple[float, float, float, float]] = []
        self.windows: list[tuple[str, float, float, float, float]] = []  # (side, u0, u1, z0, z1)
        self.doors: list[tuple[str, float, float]] = []
        self.sill = sill
        r = room
        for w in walls:
            for s in SIDES:
                fr, length = self.frames[s]
                on = (w.axis == "y" and s in "SN" and abs(w.c - (r.y0 if s == "S" else r.y1)) < 1e-6) or \
                     (w.axis == "x" and s in "EW" and abs(w.c - (r.x1 if s == "E" else r.x0)) < 1e-6)
                if not on:
                    continue
                for a0, a1, z0, z1, kind in w.openings:
                    if s == "S":
                        u0, u1 = a0 - r.x0, a1 - r.x0
                    elif s == "N":
                        u0, u1 = r.x1 - a1, r.x1 - a0
                    elif s == "E":
                        u0, u1 = a0 - r.y0, a1 - r.y0
                    else:
                        u0, u1 = r.y1 - a1, r.y1 - a0
                    if u1 <= 0 or u0 >= length:
                        continue
                    if kind == "door":
                        self.wall_occ[s].append((u0 - 0.1, u1 + 0.1, z0, z1))
                    else:  # the window and the curtains beside it, from the sill up
                        self.wall_occ[s].append((u0 - 0.4, u1 + 0.4, z0, height))
                    if kind == "door":
                        self.doors.append((s, u0, u1))
                        self.forbid.append(fr.rect(u0 - 0.1, 0.0, u1 + 0.1, 1.0))
                    else:
                        self.windows.append((s, u0, u1, z0, z1))
                        self.window_zones.append(fr.rect(u0 - 0.05, 0.0, u1 + 0.05, 0.3))

    # -------------------------------------------------------------- checks
    def wall_free(self, side: str, u0: float, u1: float, z0: float, z1: float, margin: float = 0.02) -> bool:
        return not any(u0 < b1 + margin and b0 < u1 + margin and z0 < c1 and c0 < z1
                       for b0, b1, c0, c1 in self.wall_occ[side])

    def floor_free(self, rect, height: float, gap: float = 0.05) -> bool:
        r = self.room
        if rect[0] < r.x0 - 1e-6 or rect[1] < r.y0 - 1e-6 or rect[2] > r.x1 + 1e-6 or rect[3] > r.y1 + 1e-6:
            return False
        if any(rects_overlap(rect, f) for f in self.forbid):
            return False
        if height > self.sill + 0.02 and any(rects_overlap(rect, z) for z in self.window_zones):
            return False
        return not any(rects_overlap(rect, p, gap) for p, _ in self.placed)

    def take(self, rect, height: float) -> None:
        self.placed.append((rect, height))


class _Builder:
    def __init__(self, seed: int, params: SimParams) -> None:
        self.rng = np.random.default_rng(seed)
        self.p = params
        self.objects: list[SceneObject] = []
        self.H = params.ceiling_height_m
        self._labels = mpcat40()

    # -------------------------------------------------------------- randomness
    def u(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def chance(self, p: float | None = None) -> bool:
        return bool(self.rng.random() < (self.p.optional_prob if p is None else p))

    def pick(self, group: str) -> Style:
        styles = STYLES[group]
        return styles[int(self.rng.integers(len(styles)))]

    def choice(self, seq):
        return seq[int(self.rng.integers(len(seq)))]

    # -------------------------------------------------------------- objects
    def add(self, group: str, parts, frame: Frame | None, rooms, style: Style | None = None) -> SceneObject:
        style = style or self.pick(group)
        label_name = label_of_group(group)
        world = [((frame.apply(m) if frame is not None else m), rgb) for m, rgb in parts]
        obj = SceneObject(len(self.objects) + 1, group, self._labels.id_of(label_name), style, world,
                          tuple(rooms), PRIORITY[label_name])
        self.objects.append(obj)
        return obj

    # -------------------------------------------------------------- placement
    def on_wall(self, st: _RoomState, w: float, d: float, h: float, *, sides=None, u: float | None = None,
                tries: int = 60, gap: float = 0.05) -> tuple[str, Frame] | None:
        """Stand a w x d footprint against a wall side; returns (side, object frame) or None."""
        sides = [s for s in (sides or SIDES) if st.frames[s][1] >= w + 0.04]
        if not sides:
            return None
        lengths = np.array([st.frames[s][1] for s in sides])
        for _ in range(tries):
            s = sides[int(self.rng.choice(len(sides), p=lengths / lengths.sum()))]
            fr, length = st.frames[s]
            uu = float(np.clip(u, 0.02, length - w - 0.02)) if u is not None else self.u(0.02, length - w - 0.02)
            if not st.wall_free(s, uu, uu + w, 0.0, h):
                continue
            rect = fr.rect(uu, 0.0, uu + w, d)
            if not st.floor_free(rect, h, gap):
                continue
            st.take(rect, h)
            st.wall_occ[s].append((uu, uu + w, 0.0, h))
            return s, fr.then(uu, 0.0)
        return None

    def mounted(self, st: _RoomState, w: float, z0: float, z1: float, *, sides=None, u: float | None = None,
                depth: float = 0.06, tries: int = 60) -> tuple[str, Frame] | None:
        """Hang a w-wide thing on a wall between heights z0 and z1."""
        sides = [s for s in (sides or SIDES) if st.frames[s][1] >= w + 0.3]
        if not sides:
            return None
        for _ in range(tries):
            s = self.choice(sides)
            fr, length = st.frames[s]
            uu = float(np.clip(u, 0.1, length - w - 0.1)) if u is not None else self.u(0.1, length - w - 0.1)
            if not st.wall_free(s, uu, uu + w, z0, z1, margin=0.08):
                continue
            rect = fr.rect(uu, 0.0, uu + w, depth)
            if any(rects_overlap(rect, p) and ph > z0 for p, ph in st.placed):
                continue
            st.wall_occ[s].append((uu, uu + w, z0, z1))
            return s, fr.then(uu, 0.0)
        return None

    def free(self, st: _RoomState, w: float, d: float, h: float, *, margin: float = 0.3, tries: int = 80,
             near=None) -> Frame | None:
        """A free-standing w x d footprint on the open floor (random quarter-turn)."""
        r = st.room
        for _ in range(tries):
            ang = int(self.rng.integers(4)) * 90
            ww, dd = (w, d) if ang in (0, 180) else (d, w)
            if near is not None:
                cx, cy = near[0] + self.u(-0.9, 0.9), near[1] + self.u(-0.9, 0.9)
            else:
                if r.x1 - r.x0 < ww + 2 * margin or r.y1 - r.y0 < dd + 2 * margin:
                    return None
                cx = self.u(r.x0 + margin + ww / 2, r.x1 - margin - ww / 2)
                cy = self.u(r.y0 + margin + dd / 2, r.y1 - margin - dd / 2)
            rect = (cx - ww / 2, cy - dd / 2, cx + ww / 2, cy + dd / 2)
            if not st.floor_free(rect, h):
                continue
            st.take(rect, h)
            # frame whose local [0, w] x [0, d] maps onto rect
            fr = Frame(ang, 0, 0)
            x0, y0, _, _ = fr.rect(0, 0, w, d)
            return Frame(ang, rect[0] - x0, rect[1] - y0)
        return None


# ====================================================================== object parts (local frames)
def _legs(x0, y0, x1, y1, z1, t=0.045, rgb: RGB = METAL, inset=0.03):
    return [(box(x, y, 0.0, x + t, y + t, z1), rgb) for x in (x0 + inset, x1 - inset - t)
            for y in (y0 + inset, y1 - inset - t)]


def sofa_parts(st: Style, w: float, d: float, h: float = 0.85, arm: float = 0.18):
    c = st.rgb
    return _legs(0, 0, w, d, 0.1, 0.05, (40, 40, 40)) + [
        (box(0, 0, 0.08, w, d, 0.44), c), (box(0, 0, 0.08, w, 0.22, h), c),
        (box(0, 0, 0.08, arm, d, 0.62), c), (box(w - arm, 0, 0.08, w, d, 0.62), c)]


def table_parts(st: Style, w: float, d: float, h: float = 0.75, round_top: bool = False):
    if round_top:
        r = min(w, d) / 2
        return [(cyl(w / 2, d / 2, h - 0.035, h, r, 24), st.rgb), (cyl(w / 2, d / 2, 0.0, h - 0.03, 0.05), st.rgb2),
                (cyl(w / 2, d / 2, 0.0, 0.03, 0.25, 20), st.rgb2)]
    return [(box(0, 0, h - 0.04, w, d, h), st.rgb)] + _legs(0, 0, w, d, h - 0.035, 0.05, st.rgb2)


def chair_parts(st: Style, w: float = 0.44, d: float = 0.44, seat: float = 0.46, back: float = 0.9):
    """A chair whose back is at local y = 0 and that faces +y."""
    return [(box(0, 0, seat - 0.04, w, d, seat), st.rgb), (box(0, 0, seat - 0.02, w, 0.04, back), st.rgb)] + \
        _legs(0, 0, w, d, seat - 0.03, 0.035, st.rgb2, 0.0)


def office_chair_parts(st: Style):
    c = st.rgb
    return [(cyl(0.3, 0.3, 0.0, 0.05, 0.3, 20), METAL), (cyl(0.3, 0.3, 0.04, 0.47, 0.03), METAL),
            (box(0.06, 0.06, 0.44, 0.54, 0.54, 0.52), c), (box(0.08, 0.04, 0.5, 0.52, 0.1, 1.05), c)]


def stool_parts(st: Style, h: float = 0.65, r: float = 0.18):
    legs = [(box(0.2 + 0.12 * np.cos(a) - 0.015, 0.2 + 0.12 * np.sin(a) - 0.015, 0.0,
                 0.2 + 0.12 * np.cos(a) + 0.015, 0.2 + 0.12 * np.sin(a) + 0.015, h - 0.03), st.rgb2)
            for a in np.linspace(0, 2 * np.pi, 4, endpoint=False) + np.pi / 4]
    return [(cyl(0.2, 0.2, h - 0.04, h, r, 20), st.rgb)] + legs + [(box(0.08, 0.08, 0.25, 0.32, 0.32, 0.27), st.rgb2)]


def cabinet_parts(st: Style, w: float, d: float, h: float, z0: float = 0.0, handles: int = 1):
    parts = [(box(0, 0, z0, w, d, z0 + h), st.rgb)]
    for k in range(handles):
        x = w * (k + 1) / (handles + 1)
        parts.append((box(x - 0.06, d, z0 + h - 0.12, x + 0.06, d + 0.025, z0 + h - 0.09), METAL))
    return parts


def drawers_parts(st: Style, w: float, d: float, h: float, rows: int = 4):
    parts = [(box(0, 0, 0.06, w, d, h), st.rgb)] + _legs(0, 0, w, d, 0.07, 0.05, st.rgb2, 0.02)
    for k in range(rows):
        z = 0.06 + (h - 0.06) * (k + 0.5) / rows
        parts.append((box(w / 2 - 0.08, d, z - 0.015, w / 2 + 0.08, d + 0.025, z + 0.015), METAL))
    return parts


def shelf_parts(st: Style, w: float, d: float, h: float, n: int):
    t = 0.025
    parts = [(box(0, 0, 0, t, d, h), st.rgb), (box(w - t, 0, 0, w, d, h), st.rgb),
             (box(0, 0, h - t, w, d, h), st.rgb), (box(0, 0, 0, w, 0.012, h), st.rgb)]
    levels = [0.05 + k * (h - 0.1) / n for k in range(n)]
    parts += [(box(0, 0, z, w, d, z + t), st.rgb) for z in levels]
    return parts, [z + t for z in levels]


def books_parts(rng, st: Style, x0: float, x1: float, z: float, d: float):
    """A row of touching books from x0 to x1 standing on a shelf at height z."""
    parts, x = [], x0
    while x < x1 - 0.02:
        t = float(rng.uniform(0.02, 0.05))
        t = min(t, x1 - x)
        hh = float(rng.uniform(0.17, 0.28))
        col = st.rgb if rng.random() < 0.5 else st.rgb2
        col = tuple(int(np.clip(c + rng.integers(-40, 41), 0, 255)) for c in col)
        parts.append((box(x, 0.03, z, x + t, 0.03 + d, z + hh), col))
        x += t
    return parts


def plant_parts(rng, st: Style, r: float, h: float, cx: float, cy: float, z0: float = 0.0):
    pot_h = 0.32 * h
    parts = [(cyl(cx, cy, z0, z0 + pot_h, r, 16), TERRACOTTA if rng.random() < 0.6 else (236, 236, 232))]
    n = int(rng.integers(3, 6))
    for k in range(n):  # foliage stays within 1.45 r of the pot's axis
        a = 2 * np.pi * k / n + rng.uniform(0, 0.5)
        rr = r * rng.uniform(0.2, 0.6)
        zc = z0 + pot_h + (h - pot_h) * rng.uniform(0.3, 0.7)
        parts.append((ellipsoid(cx + rr * np.cos(a), cy + rr * np.sin(a), zc, r * 0.85, r * 0.85,
                                (h - pot_h) * 0.45), st.rgb if k % 2 == 0 else st.rgb2))
    parts.append((cyl(cx, cy, z0 + pot_h - 0.05, z0 + h * 0.8, 0.02), (90, 110, 50)))
    return parts


def floor_lamp_parts(st: Style):
    return [(cyl(0.2, 0.2, 0.0, 0.03, 0.16, 20), st.rgb), (cyl(0.2, 0.2, 0.02, 1.5, 0.015, 8), st.rgb),
            (cyl(0.2, 0.2, 1.42, 1.72, 0.2, 20), st.rgb2)]


def desk_lamp_parts(st: Style, z0: float):
    return [(cyl(0.1, 0.1, z0, z0 + 0.02, 0.08), st.rgb), (cyl(0.1, 0.1, z0, z0 + 0.35, 0.012, 8), st.rgb),
            (cone(0.1, 0.1, z0 + 0.28, 0.14, 0.1), st.rgb)]


def ceiling_lamp_parts(st: Style, H: float, drop: float):
    if drop < 0.1:  # flush: a disc against the ceiling with a shallow dome under it
        return [(cyl(0, 0, H - 0.05, H, 0.22, 24), st.rgb), (ellipsoid(0, 0, H - 0.05, 0.18, 0.18, 0.05), st.rgb)]
    return [(cyl(0, 0, H - drop, H, 0.01, 8), METAL), (cyl(0, 0, H - drop - 0.18, H - drop + 0.01, 0.2, 20), st.rgb)]


def curtain_parts(st: Style, u0: float, u1: float, z0: float, z1: float, v: float):
    w = u1 - u0
    folds = max(2, int(round(w / 0.12)))
    amp = 0.03

    def wave(s, t):
        off = np.zeros((len(s), 3))
        off[:, 1] = amp * np.sin(2 * np.pi * s * folds)
        return off

    return [(grid_surface((u0, v, z0), (w, 0, 0), (0, 0, z1 - z0), folds * 6, 4, wave), st.rgb)]


def blinds_parts(st: Style, w: float, z0: float, z1: float, venetian: bool):
    if not venetian:  # roller: roller tube, fabric panel, bottom bar
        return [(cyl_x(0, w, 0.06, z1 - 0.03, 0.03), st.rgb2), (box(0.02, 0.055, z0, w - 0.02, 0.06, z1 - 0.03), st.rgb),
                (box(0.02, 0.045, z0 - 0.02, w - 0.02, 0.07, z0), st.rgb2)]
    parts = [(box(0, 0.03, z1 - 0.05, w, 0.09, z1), st.rgb)]
    z = z1 - 0.1
    while z > z0:
        parts.append((box(0.01, 0.035, z, w - 0.01, 0.085, z + 0.006), st.rgb))
        z -= 0.06
    parts += [(box(x, 0.055, max(z, z0), x + 0.01, 0.065, z1 - 0.04), st.rgb2) for x in (0.15 * w, 0.85 * w - 0.01)]
    return parts


# ====================================================================== the layout
def _snap(x: float) -> float:
    return round(x * 10) / 10


def _walls_of(rooms: list[Room]) -> list[Wall]:
    lines: dict[tuple[str, float], list[tuple[float, float, int]]] = {}
    for r in rooms:
        for key, span in (((("y", r.y0)), (r.x0, r.x1)), (("y", r.y1), (r.x0, r.x1)),
                          (("x", r.x0), (r.y0, r.y1)), (("x", r.x1), (r.y0, r.y1))):
            lines.setdefault((key[0], round(key[1], 3)), []).append((span[0], span[1], r.index))
    walls = []
    for (axis, c), spans in lines.items():
        cuts = sorted({round(v, 3) for a, b, _ in spans for v in (a, b)})
        for a, b in zip(cuts[:-1], cuts[1:]):
            rs = tuple(ri for lo, hi, ri in spans if lo <= a + 1e-6 and hi >= b - 1e-6)
            if rs:
                walls.append(Wall(axis, c, a, b, rs))
    return walls


def _wall_mesh(w: Wall, H: float, tile: float) -> trimesh.Trimesh:
    """The wall plane minus its openings, as tessellated rectangles."""
    cuts = sorted({w.lo, w.hi, *[a for o in w.openings for a in o[:2]]})
    meshes = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        mid = (a + b) / 2
        ops = [o for o in w.openings if o[0] <= mid <= o[1]]
        zs = [(0.0, H)] if not ops else [(0.0, ops[0][2]), (ops[0][3], H)]
        for z0, z1 in zs:
            if z1 - z0 < 1e-6:
                continue
            if w.axis == "y":
                meshes.append(tiled_rect((a, w.c, z0), (b - a, 0, 0), (0, 0, z1 - z0), tile))
            else:
                meshes.append(tiled_rect((w.c, a, z0), (0, b - a, 0), (0, 0, z1 - z0), tile))
    return trimesh.util.concatenate(meshes)


def _add_opening(b: _Builder, wall: Wall, width: float, z0: float, z1: float, kind: str,
                 margin: float = 0.2, tries: int = 40) -> tuple[float, float] | None:
    if wall.length < width + 2 * margin:
        return None
    for _ in range(tries):
        a0 = round(b.u(wall.lo + margin, wall.hi - margin - width), 2)
        a1 = a0 + width
        if all(a1 + 0.3 < o0 or a0 - 0.3 > o1 for o0, o1, *_ in wall.openings):
            wall.openings.append((a0, a1, z0, z1, kind))
            return a0, a1
    return None


def _layout(b: _Builder, kind: str) -> tuple[float, float, list[Room]]:
    p = b.p
    if kind == "one-room":
        W, D = p.one_room_size_m
        return W, D, [Room(0, "living", 0.0, 0.0, W, D)]
    for _ in range(50):
        W, D = _snap(b.u(*p.house_width_m)), _snap(b.u(*p.house_depth_m))
        if W * D >= p.min_floor_area_m2:
            break
    d1 = _snap(D * b.u(*p.front_depth_frac))
    a = _snap(W * b.u(*p.living_width_frac))
    fr = np.array(p.back_width_frac) * b.rng.uniform(0.9, 1.1, 3)
    wb = [_snap(x) for x in fr / fr.sum() * W]
    wb[0], wb[1] = max(wb[0], 3.4), max(wb[1], 2.0)
    wb[2] = round(W - wb[0] - wb[1], 1)
    back = ["bedroom", "bathroom", "office"]
    order = [back[i] for i in b.rng.permutation(3)]
    widths = {k: wv for k, wv in zip(back, wb)}
    mirror = b.chance(0.5)
    rooms: list[Room] = []

    def add(kind_, x0, y0, x1, y1):
        if mirror:
            x0, x1 = round(W - x1, 3), round(W - x0, 3)
        rooms.append(Room(len(rooms), kind_, x0, y0, x1, y1))

    add("living", 0.0, 0.0, a, d1)
    add("kitchen", a, 0.0, W, d1)
    x = 0.0
    for k in order:
        x1 = round(x + widths[k], 3) if k != order[-1] else W
        add(k, x, d1, x1, D)
        x = x1
    return W, D, rooms


def _openings(b: _Builder, rooms: list[Room], walls: list[Wall]) -> None:
    p = b.p

    def shared(i, j):
        ws = [w for w in walls if set(w.rooms) == {i, j}]
        return max(ws, key=lambda w: w.length) if ws else None

    def exterior(i, axis=None):
        return sorted([w for w in walls if w.rooms == (i,) and (axis is None or w.axis == axis)],
                      key=lambda w: -w.length)

    by_kind = {r.kind: r.index for r in rooms}
    liv = by_kind["living"]
    # front door: the living room's longest exterior wall on the street side (y = 0)
    front = [w for w in exterior(liv, "y") if w.c == 0.0] or exterior(liv)
    if front:
        _add_opening(b, front[0], p.door_width_m + 0.1, 0.0, p.door_height_m, "door", margin=0.5)
    pairs = []
    if "kitchen" in by_kind:
        pairs.append((liv, by_kind["kitchen"]))
    for k in ("bedroom", "bathroom", "office"):
        if k not in by_kind:
            continue
        i = by_kind[k]
        cands = [(shared(i, j), j) for j in (liv, by_kind["kitchen"])]
        cands = [(w, j) for w, j in cands if w is not None and w.length >= p.door_width_m + 0.5]
        if not cands:
            cands = [(shared(i, j), j) for j in by_kind.values() if j != i and shared(i, j) is not None]
        if cands:
            pairs.append((max(cands, key=lambda c: c[0].length)[1], i))
    for i, j in pairs:
        w = shared(i, j)
        if w is not None:
            _add_opening(b, w, p.door_width_m, 0.0, p.door_height_m, "door")
    # windows: every room on its longest exterior wall; living room and kitchen try a second one
    for r in rooms:
        ext = exterior(r.index)
        if not ext:
            continue
        if r.kind == "bathroom":
            _add_opening(b, ext[0], 0.6, 1.4, 2.0, "window", margin=0.4)
            continue
        wdt = round(b.u(*p.window_width_m), 2)
        _add_opening(b, ext[0], wdt, p.window_sill_m, p.window_sill_m + p.window_height_m, "window", margin=0.4)
        if r.kind in ("living", "kitchen") and len(ext) > 1 and ext[1].length > 2.0:
            _add_opening(b, ext[1], min(wdt, 1.2), p.window_sill_m, p.window_sill_m + p.window_height_m,
                         "window", margin=0.4)


def _structure(b: _Builder, rooms: list[Room], walls: list[Wall], W: float, D: float) -> None:
    """Floors, ceilings, walls, doors and windows as objects."""
    p, H = b.p, b.H
    paint = b.pick("wall")
    tiles = b.pick("tiled_wall")
    ceiling = b.pick("ceiling")
    wood_floor = b.pick("floor")
    for r in rooms:
        fl = b.pick("tiled_floor") if r.kind in ("kitchen", "bathroom") else \
            (wood_floor if r.kind != "bedroom" or b.chance(0.5) else b.pick("floor"))
        grp = "tiled_floor" if r.kind in ("kitchen", "bathroom") else "floor"
        rect = ((r.x0, r.y0, 0.0), (r.x1 - r.x0, 0, 0), (0, r.y1 - r.y0, 0))
        b.add(grp, [(tiled_rect(*rect, p.plane_tile_m), fl.rgb)], None, [r.index], fl)
        top = ((r.x0, r.y0, H), (r.x1 - r.x0, 0, 0), (0, r.y1 - r.y0, 0))
        b.add("ceiling", [(tiled_rect(*top, p.plane_tile_m), ceiling.rgb)], None, [r.index], ceiling)
    bath = {r.index for r in rooms if r.kind == "bathroom"}
    for w in walls:
        style, grp = (tiles, "tiled_wall") if set(w.rooms) <= bath else (paint, "wall")
        b.add(grp, [(_wall_mesh(w, H, p.plane_tile_m), style.rgb)], None, w.rooms, style)
    door_style = b.pick("door")
    win_style = b.pick("window")
    for w in walls:
        for a0, a1, z0, z1, kind in w.openings:
            r = rooms[w.rooms[-1]]
            # the frame of the wall seen from room r (local y into r)
            side = ("S" if abs(w.c - r.y0) < 1e-6 else "N") if w.axis == "y" else \
                ("W" if abs(w.c - r.x0) < 1e-6 else "E")
            fr, length = r.side(side)
            if side == "S":
                u0 = a0 - r.x0
            elif side == "N":
                u0 = r.x1 - a1
            elif side == "E":
                u0 = a0 - r.y0
            else:
                u0 = r.y1 - a1
            width = a1 - a0
            f = fr.then(u0, 0.0)
            if kind == "door":
                c = door_style.rgb
                if w.exterior or not b.chance(p.door_open_prob):
                    parts = [(box(0.01, -0.02, 0.0, width - 0.01, 0.02, z1 - 0.01), c),
                             (cyl_y(width - 0.1, 0.02, 0.08, 1.0, 0.02), METAL)]
                else:  # open into room r, hinged at u0
                    parts = [(box(0.0, 0.02, 0.0, 0.04, width, z1 - 0.01), c),
                             (cyl_x(0.04, 0.1, width - 0.1, 1.0, 0.02), METAL)]
                b.add("door", parts, f, w.rooms, door_style)
            else:
                c, c2 = win_style.rgb, win_style.rgb2
                t = 0.05
                parts = [(box(0, -0.005, z0, width, 0.005, z1), c),
                         (box(0, -0.04, z0, t, 0.04, z1), c2), (box(width - t, -0.04, z0, width, 0.04, z1), c2),
                         (box(0, -0.04, z0, width, 0.04, z0 + t), c2), (box(0, -0.04, z1 - t, width, 0.04, z1), c2),
                         (box(width / 2 - 0.02, -0.03, z0, width / 2 + 0.02, 0.03, z1), c2),
                         (box(-0.03, 0.0, z0 - 0.03, width + 0.03, 0.14, z0), c2)]
                b.add("window", parts, f, w.rooms, win_style)


# ====================================================================== furnishing
def _window_dressing(b: _Builder, st: _RoomState, prefer: str) -> None:
    """Curtains (with a rod) or blinds at every window of the room."""
    H = b.H
    for side, u0, u1, z0, z1 in st.windows:
        fr, _ = st.frames[side]
        kind = prefer if prefer != "either" else b.choice(["curtain", "blinds"])
        if kind == "curtain":  # blinds instead when something tall stands under the curtains
            near = fr.rect(u0 - 0.35, 0.0, u1 + 0.35, 0.18)
            if any(rects_overlap(near, q) and qh > z0 - 0.05 for q, qh in st.placed):
                kind = "blinds"
        if kind == "curtain":
            top = min(H - 0.08, z1 + 0.2)
            rod = STYLES["misc"][1]  # a metal curtain rod
            f = fr.then(u0 - 0.35, 0.0)
            wdt = u1 - u0 + 0.7
            b.add("misc", [(cyl_x(0, wdt, 0.12, top, 0.012), rod.rgb),
                           (box(0.05, 0.0, top - 0.02, 0.08, 0.12, top + 0.01), rod.rgb),
                           (box(wdt - 0.08, 0.0, top - 0.02, wdt - 0.05, 0.12, top + 0.01), rod.rgb)],
                  f, [st.room.index], rod)
            style = b.pick("curtain")
            pw = 0.45
            panels = ((0.02, 0.02 + pw), (wdt - 0.02 - pw, wdt - 0.02))
            rects = [f.rect(a, 0.0, bb, 0.18) for a, bb in panels]
            # floor-length where the floor below is free, else down to the sill
            bottom = 0.02 if all(st.floor_free(r, 0.0, gap=0.0) for r in rects) else z0 - 0.02
            for (a, bb), r in zip(panels, rects):
                b.add("curtain", curtain_parts(style, a, bb, bottom, top - 0.012, 0.12), f, [st.room.index], style)
                st.take(r, top)
        else:
            style = b.pick("blinds")
            venetian = style.pattern == "striped"
            low = z0 + (z1 - z0) * b.u(0.0, 0.5)
            b.add("blinds", blinds_parts(style, u1 - u0, low, z1, venetian), fr.then(u0, 0.0), [st.room.index], style)


def _ceiling_lamp(b: _Builder, st: _RoomState, x=None, y=None) -> None:
    r = st.room
    style = b.pick("ceiling_lamp")
    drop = 0.0 if b.chance(0.4) else b.u(0.3, 0.6)
    f = Frame(0, (r.x0 + r.x1) / 2 if x is None else x, (r.y0 + r.y1) / 2 if y is None else y)
    b.add("ceiling_lamp", ceiling_lamp_parts(style, b.H, drop), f, [r.index], style)


def _picture(b: _Builder, st: _RoomState, *, sides=None, u_center=None, wmax: float = 1.0) -> None:
    w, h = b.u(0.45, wmax), b.u(0.35, 0.75)
    z0 = b.u(1.25, 1.5)
    u = None if u_center is None else u_center - w / 2
    got = b.mounted(st, w, z0, z0 + h, sides=sides, u=u)
    if got:
        style = b.pick("picture")
        b.add("picture", [(box(0, 0.005, z0, w, 0.035, z0 + h), style.rgb),
                          (box(-0.02, 0.005, z0 - 0.02, w + 0.02, 0.03, z0 + h + 0.02), (60, 45, 30))],
              got[1], [st.room.index], style)


def _plant(b: _Builder, st: _RoomState, big: bool = True) -> None:
    r, h = (b.u(0.18, 0.25), b.u(0.9, 1.4)) if big else (b.u(0.1, 0.14), b.u(0.4, 0.6))
    got = b.on_wall(st, 3 * r, 3 * r, h)
    if got:
        style = b.pick("plant")
        b.add("plant", plant_parts(b.rng, style, r, h, 1.5 * r, 1.5 * r), got[1], [st.room.index], style)


def _shelving(b: _Builder, st: _RoomState, books: bool = True) -> None:
    w, d, h = b.u(0.8, 1.2), 0.34, b.u(1.6, 2.0)
    got = b.on_wall(st, w, d, h)
    if not got:
        return
    style = b.pick("shelving")
    parts, levels = shelf_parts(style, w, d, h, 5)
    b.add("shelving", parts, got[1], [st.room.index], style)
    if books:
        for z in [levels[k] for k in sorted(b.rng.choice(len(levels) - 1, 2, replace=False))]:
            bs = b.pick("books")
            x0 = b.u(0.03, 0.2)
            b.add("books", books_parts(b.rng, bs, x0, x0 + b.u(0.35, w - 0.3), z, 0.2), got[1], [st.room.index], bs)
        if b.chance(0.6):
            os_ = b.pick("objects")
            z = levels[-1]
            b.add("objects", [(cyl(w - 0.15, 0.15, z, z + 0.2, 0.06), os_.rgb)], got[1], [st.room.index], os_)


def _furnish_living(b: _Builder, st: _RoomState) -> None:
    ri = [st.room.index]
    # sofa with cushions, coffee table in front, picture above
    w, d = b.u(1.8, 2.3), 0.9
    got = b.on_wall(st, w, d, 0.85)
    if got:
        side, f = got
        style = b.pick("sofa")
        b.add("sofa", sofa_parts(style, w, d), f, ri, style)
        n = 2 if w < 2.05 else 3
        cw = 0.44
        gaps = (w - 0.36 - n * cw) / (n + 1)
        for k in range(n):
            x = 0.18 + gaps * (k + 1) + cw * k
            cs_ = b.pick("cushion")
            b.add("cushion", [(box(x, 0.22, 0.44, x + cw, 0.37, 0.86), cs_.rgb)], f, ri, cs_)
        u_sofa = st.wall_occ[side][-1][0]
        _picture(b, st, sides=[side], u_center=u_sofa + w / 2, wmax=1.2)
        ctw, ctd = b.u(0.9, 1.2), b.u(0.5, 0.65)
        cf = f.then(w / 2 - ctw / 2, d + 0.38)
        rect = cf.rect(0, 0, ctw, ctd)
        if st.floor_free(rect, 0.45):
            st.take(rect, 0.45)
            cts = b.pick("coffee_table")
            b.add("coffee_table", table_parts(cts, ctw, ctd, 0.44), cf, ri, cts)
            obj = b.pick("objects")
            b.add("objects", [(ellipsoid(ctw / 2, ctd / 2, 0.5, 0.12, 0.12, 0.06), obj.rgb)], cf, ri, obj)
        # tv on a stand, preferably facing the sofa
        tw = b.u(1.3, 1.7)
        tv_at = b.on_wall(st, tw, 0.42, 0.5, sides=[OPPOSITE[side]]) or b.on_wall(st, tw, 0.42, 0.5)
    else:
        tw = b.u(1.3, 1.7)
        tv_at = b.on_wall(st, tw, 0.42, 0.5)
    if tv_at:
        _, tf = tv_at
        fs = b.pick("furniture")
        b.add("furniture", cabinet_parts(fs, tw, 0.42, 0.42, 0.08, 2) + _legs(0, 0, tw, 0.42, 0.09, 0.04, METAL),
              tf, ri, fs)
        sw = min(tw - 0.2, b.u(1.0, 1.3))
        x0 = (tw - sw) / 2
        tvs = b.pick("tv")
        b.add("tv", [(box(x0, 0.14, 0.62, x0 + sw, 0.19, 0.62 + sw * 0.56), tvs.rgb),
                     (box(tw / 2 - 0.04, 0.15, 0.5, tw / 2 + 0.04, 0.18, 0.64), tvs.rgb2),
                     (box(tw / 2 - 0.18, 0.08, 0.5, tw / 2 + 0.18, 0.26, 0.52), tvs.rgb2)], tf, ri, tvs)
    # fireplace, armchair, pouf/ottoman, floor lamp, shelving with books, plant
    if b.chance():
        got = b.on_wall(st, 1.6, 0.6, 1.1)
        if got:  # two jambs, a lintel, a mantel shelf, a dark back and a hearth slab
            fs = b.pick("fireplace")
            c, c2 = fs.rgb, fs.rgb2
            b.add("fireplace", [(box(0.1, 0, 0, 0.45, 0.35, 1.0), c), (box(1.15, 0, 0, 1.5, 0.35, 1.0), c),
                                (box(0.4, 0, 0.7, 1.2, 0.35, 1.0), c), (box(0.05, 0, 1.0, 1.55, 0.42, 1.08), c2),
                                (box(0.4, 0, 0, 1.2, 0.05, 0.7), (40, 36, 34)),
                                (box(0.0, 0, 0, 1.6, 0.6, 0.05), c2)], got[1], ri, fs)
    got = b.on_wall(st, 0.82, 0.82, 0.85)
    if got:
        style = b.pick("armchair")
        b.add("armchair", sofa_parts(style, 0.82, 0.82, 0.85, 0.14), got[1], ri, style)
    seat = b.pick("seating")
    if seat.caption.startswith("a round"):
        fr = b.free(st, 0.56, 0.56, 0.42)
        if fr:
            b.add("seating", [(cyl(0.28, 0.28, 0.0, 0.42, 0.28, 20), seat.rgb)], fr, ri, seat)
    else:
        fr = b.free(st, 0.8, 0.5, 0.45)
        if fr:
            b.add("seating", [(box(0, 0, 0.1, 0.8, 0.5, 0.45), seat.rgb)] + _legs(0, 0, 0.8, 0.5, 0.11, 0.04, WOOD),
                  fr, ri, seat)
    got = b.on_wall(st, 0.4, 0.4, 1.75)
    if got:
        ls = b.pick("floor_lamp")
        b.add("floor_lamp", floor_lamp_parts(ls), got[1], ri, ls)
    _shelving(b, st)
    _plant(b, st)
    _picture(b, st)
    _ceiling_lamp(b, st)
    _window_dressing(b, st, "curtain")


def _furnish_kitchen(b: _Builder, st: _RoomState) -> None:
    ri = [st.room.index]
    H = b.H
    # the counter run: the longest door-free stretch of wall
    best = None
    for s in SIDES:
        fr, length = st.frames[s]
        blocks = sorted((u0 - 0.15, u1 + 0.15) for side, u0, u1 in st.doors if side == s)
        a = 0.02
        for u0, u1 in blocks + [(length - 0.02, length)]:
            if u0 - a > (best[2] - best[1] if best else 0):
                best = (s, a, u0)
            a = max(a, u1)
    if best and best[2] - best[1] >= 1.8:
        s, a, bnd = best
        fr, length = st.frames[s]
        run = min(bnd - a, 3.9)
        fridge_first = b.chance(0.5)
        fridge = 0.72
        units_len = run - fridge
        n = int(units_len // 0.6)
        start = a + (fridge if fridge_first else 0.0)
        fridge_u = a if fridge_first else start + n * 0.6
        # fridge (tall: not in front of a window)
        if st.wall_free(s, fridge_u, fridge_u + fridge, 0.0, H):
            rect = fr.rect(fridge_u, 0, fridge_u + fridge, 0.68)
            if st.floor_free(rect, 1.85):
                st.take(rect, 1.85)
                st.wall_occ[s].append((fridge_u, fridge_u + fridge, 0, 1.85))
                fs = b.pick("appliances")
                b.add("appliances", cabinet_parts(fs, fridge - 0.02, 0.68, 1.85, 0.0, 1) +
                      [(box(0.05, 0.68, 1.0, 0.08, 0.71, 1.5), METAL)], fr.then(fridge_u + 0.01, 0.0), ri, fs)
        sink_k = int(b.rng.integers(n)) if n else -1
        oven_k = int((sink_k + 2) % n) if n >= 3 else -1
        kc = b.pick("kitchen_cabinet")
        placed_units = []
        for k in range(n):
            uu = start + 0.6 * k
            rect = fr.rect(uu, 0, uu + 0.6, 0.6)
            if not st.floor_free(rect, 0.9, gap=-0.01):
                continue
            st.take(rect, 0.9)
            uf = fr.then(uu, 0.0)
            placed_units.append(uu)
            if k == oven_k:
                os_ = b.pick("oven")
                b.add("oven", [(box(0.01, 0, 0.0, 0.59, 0.58, 0.86), os_.rgb),
                               (box(0.06, 0.58, 0.12, 0.54, 0.6, 0.6), os_.rgb2),
                               (box(0.06, 0.58, 0.7, 0.54, 0.6, 0.8), METAL)], uf, ri, os_)
            else:
                b.add("kitchen_cabinet", cabinet_parts(kc, 0.6, 0.58, 0.78, 0.08, 1) +
                      [(box(0.02, 0.0, 0.0, 0.58, 0.5, 0.08), (50, 50, 50))], uf, ri, kc)
        if placed_units:
            u_lo, u_hi = min(placed_units), max(placed_units) + 0.6
            st.wall_occ[s].append((u_lo, u_hi, 0.0, 0.92))
            cs_ = b.pick("counter")
            b.add("counter", [(box(0, 0, 0.86, u_hi - u_lo, 0.62, 0.9), cs_.rgb),
                              (box(0, 0, 0.9, u_hi - u_lo, 0.015, 1.0), cs_.rgb)], fr.then(u_lo, 0.0), ri, cs_)
            if sink_k >= 0 and start + 0.6 * sink_k in placed_units:
                su = start + 0.6 * sink_k
                ss = b.pick("kitchen_sink")
                x0, x1, y0, y1, zb = 0.07, 0.53, 0.1, 0.5, 0.7
                t = 0.015
                b.add("kitchen_sink", [(box(x0, y0, zb, x1, y1, zb + t), ss.rgb),
                                       (box(x0, y0, zb, x0 + t, y1, 0.905), ss.rgb),
                                       (box(x1 - t, y0, zb, x1, y1, 0.905), ss.rgb),
                                       (box(x0, y0, zb, x1, y0 + t, 0.905), ss.rgb),
                                       (box(x0, y1 - t, zb, x1, y1, 0.905), ss.rgb),
                                       (cyl(0.3, 0.06, 0.89, 1.2, 0.015, 8), METAL),
                                       (box(0.29, 0.06, 1.18, 0.31, 0.25, 1.2), METAL)], fr.then(su, 0.0), ri, ss)
            free_units = [uu for uu in placed_units if abs(uu - (start + 0.6 * sink_k)) > 1e-6
                          and abs(uu - (start + 0.6 * oven_k)) > 1e-6]
            if free_units:
                uu = b.choice(free_units)
                ms = b.pick("microwave")
                b.add("microwave", [(box(0.05, 0.1, 0.9, 0.55, 0.46, 1.19), ms.rgb),
                                    (box(0.08, 0.46, 0.95, 0.4, 0.47, 1.15), ms.rgb2)], fr.then(uu, 0.0), ri, ms)
                if len(free_units) > 1:
                    uu2 = b.choice([x for x in free_units if x != uu])
                    ob = b.pick("objects")
                    b.add("objects", [(cyl(0.3, 0.3, 0.9, 1.1, 0.09), ob.rgb),
                                      (box(0.37, 0.27, 0.95, 0.42, 0.33, 1.06), ob.rgb)], fr.then(uu2, 0.0), ri, ob)
            # wall cabinets above the counter where the wall is free
            wc = b.pick("wall_cabinet")
            nwc = 0
            for uu in placed_units:
                if nwc >= 3:
                    break
                if st.wall_free(s, uu, uu + 0.6, 1.45, 2.15, margin=0.0):
                    st.wall_occ[s].append((uu, uu + 0.6, 1.45, 2.15))
                    b.add("wall_cabinet", cabinet_parts(wc, 0.6, 0.35, 0.7, 1.45, 1), fr.then(uu, 0.0), ri, wc)
                    nwc += 1
    # dining table with chairs
    tw, td = b.u(1.2, 1.5), b.u(0.8, 0.9)
    fr_t = b.free(st, tw + 1.0, td + 1.0, 0.9, margin=0.2)
    table_xy = None
    if fr_t:
        ts = b.pick("table")
        tf = fr_t.then(0.5, 0.5)
        b.add("table", table_parts(ts, tw, td, 0.75, "round" in ts.caption), tf, ri, ts)
        table_xy = tf.point(tw / 2, td / 2)
        chs = b.pick("chair")
        per_side = 2 if tw >= 1.3 else 1
        for k in range(per_side):
            x = tw * (k + 1) / (per_side + 1) - 0.22
            b.add("chair", chair_parts(chs), tf.then(x, -0.40), ri, chs)  # one side, facing the table
            b.add("chair", chair_parts(chs), tf.then(x + 0.44, td + 0.40, 180), ri, chs)  # the other side
    # stools
    ss = b.pick("stool")
    for _ in range(2):
        fr = b.free(st, 0.4, 0.4, 0.66, margin=0.15)
        if fr:
            b.add("stool", stool_parts(ss), fr, ri, ss)
    if b.chance():
        _plant(b, st, big=False)
    if table_xy:
        _ceiling_lamp(b, st, *table_xy)
    else:
        _ceiling_lamp(b, st)
    _window_dressing(b, st, "blinds")


def _furnish_bedroom(b: _Builder, st: _RoomState) -> None:
    ri = [st.room.index]
    bw, bl = (1.6, 2.05) if b.chance(0.75) else (1.0, 2.0)
    got, stands = None, (0.03, bw + 0.52)
    for extra, stands in ((1.0, (0.03, bw + 0.52)), (0.5, (0.03,)), (0.0, ())):
        for s in sorted(SIDES, key=lambda s: (any(d[0] == s for d in st.doors), -st.frames[s][1])):
            got = b.on_wall(st, bw + extra, bl, 0.9, sides=[s], tries=30)  # bed plus bedside cabinets
            if got:
                break
        if got:
            break
    if got:
        side, f = got
        bf = f.then(0.5 if stands else 0.0, 0.0)
        style = b.pick("bed")
        b.add("bed", [(box(0, 0, 0.08, bw, bl, 0.32), style.rgb2), (box(0.02, 0.04, 0.32, bw - 0.02, bl - 0.02, 0.55),
                                                                     style.rgb),
                      (box(0, 0, 0.08, bw, 0.06, 0.9), style.rgb2)] + _legs(0, 0, bw, bl, 0.09, 0.06, style.rgb2, 0.0),
              bf, ri, style)
        ps = b.pick("pillow")
        for x in ([0.12, bw / 2 + 0.04] if bw > 1.2 else [0.2]):
            b.add("pillow", [(box(x, 0.08, 0.55, x + min(0.6, bw / 2 - 0.16), 0.45, 0.7), ps.rgb)], bf, ri, ps)
        if b.chance():
            cl = b.pick("clothes")
            b.add("clothes", [(box(bw / 2 - 0.2, bl - 0.45, 0.55, bw / 2 + 0.2, bl - 0.15, 0.62), cl.rgb),
                              (box(bw / 2 - 0.17, bl - 0.42, 0.62, bw / 2 + 0.17, bl - 0.18, 0.68), cl.rgb2)],
                  bf, ri, cl)
        ns = b.pick("nightstand")
        lamp = b.pick("desk_lamp")
        for x in stands:
            b.add("nightstand", cabinet_parts(ns, 0.45, 0.4, 0.5, 0.0, 1), f.then(x, 0.0), ri, ns)
            b.add("desk_lamp", desk_lamp_parts(lamp, 0.5), f.then(x + 0.12, 0.08), ri, lamp)
        u_bed = st.wall_occ[side][-1][0]
        _picture(b, st, sides=[side], u_center=u_bed + (0.5 if stands else 0.0) + bw / 2)
        if b.chance():
            fr2 = bf.then(bw / 2 - 0.6, bl + 0.1)
            rect = fr2.rect(0, 0, 1.2, 0.4)
            if st.floor_free(rect, 0.48):
                st.take(rect, 0.48)
                bs = STYLES["seating"][1]
                b.add("seating", [(box(0, 0, 0.42, 1.2, 0.4, 0.47), bs.rgb), (box(0, 0, 0, 0.05, 0.4, 0.42), bs.rgb),
                                  (box(1.15, 0, 0, 1.2, 0.4, 0.42), bs.rgb)], fr2, ri, bs)
    # chest of drawers with a mirror or a picture above, wardrobe, clothes rack or coat rack
    cw = b.u(0.8, 1.1)
    got = b.on_wall(st, cw, 0.46, 0.95)
    if got:
        side, f = got
        cs_ = b.pick("chest_of_drawers")
        b.add("chest_of_drawers", drawers_parts(cs_, cw, 0.46, 0.9), f, ri, cs_)
        u_c = st.wall_occ[side][-1][0]
        if b.chance():
            ms = STYLES["mirror"][0]
            got2 = b.mounted(st, 0.6, 1.2, 1.8, sides=[side], u=u_c + cw / 2 - 0.3)
            if got2:
                b.add("mirror", [(cyl_y(0.3, 0.005, 0.025, 1.5, 0.3, 24), ms.rgb)], got2[1], ri, ms)
        else:
            _picture(b, st, sides=[side], u_center=u_c + cw / 2, wmax=0.8)
    ww = b.u(1.0, 1.4)
    got = b.on_wall(st, ww, 0.6, 2.05)
    if got:
        ws = b.pick("wardrobe")
        b.add("wardrobe", cabinet_parts(ws, ww, 0.6, 2.05, 0.0, 2), got[1], ri, ws)
    if b.chance():
        got = b.on_wall(st, 1.0, 0.45, 1.6)
        if got:
            rs = STYLES["coat_rack"][1]
            b.add("coat_rack", [(box(0, 0, 0, 0.04, 0.45, 1.6), rs.rgb), (box(0.96, 0, 0, 1.0, 0.45, 1.6), rs.rgb),
                                (box(0, 0.2, 1.56, 1.0, 0.24, 1.6), rs.rgb), (box(0, 0, 0, 1.0, 0.45, 0.04), rs.rgb)],
                  got[1], ri, rs)
            hc = STYLES["hanging_clothes"][0]
            b.add("hanging_clothes", [(box(0.1, 0.1, 0.85, 0.85, 0.34, 1.56), hc.rgb)], got[1], ri, hc)
    else:
        got = b.on_wall(st, 0.5, 0.5, 1.8)
        if got:
            rs = STYLES["coat_rack"][0]
            b.add("coat_rack", [(cyl(0.25, 0.25, 0, 0.03, 0.22, 16), rs.rgb), (cyl(0.25, 0.25, 0, 1.8, 0.02, 8), rs.rgb),
                                (box(0.1, 0.24, 1.7, 0.4, 0.26, 1.72), rs.rgb)], got[1], ri, rs)
            hc = STYLES["hanging_clothes"][1]
            b.add("hanging_clothes", [(box(0.12, 0.26, 0.9, 0.38, 0.4, 1.7), hc.rgb)], got[1], ri, hc)
    if b.chance():
        _plant(b, st, big=True)
    _ceiling_lamp(b, st)
    _window_dressing(b, st, "curtain")


def _furnish_bathroom(b: _Builder, st: _RoomState) -> None:
    ri = [st.room.index]
    H = b.H
    shower = b.chance(0.5)
    if not shower:
        got = b.on_wall(st, 1.7, 0.75, 0.58, tries=80)
        if got:
            ts = b.pick("bathtub")
            t = 0.06
            b.add("bathtub", [(box(0, 0, 0, 1.7, 0.75, 0.06), ts.rgb), (box(0, 0, 0, t, 0.75, 0.58), ts.rgb),
                              (box(1.7 - t, 0, 0, 1.7, 0.75, 0.58), ts.rgb), (box(0, 0, 0, 1.7, t, 0.58), ts.rgb),
                              (box(0, 0.75 - t, 0, 1.7, 0.75, 0.58), ts.rgb)], got[1], ri, ts)
        else:
            shower = True
    if shower:
        got, at_end = None, False
        for s in SIDES:  # in a corner: the glass panels close the two open sides
            _, length = st.frames[s]
            got = b.on_wall(st, 0.9, 0.9, 2.0, sides=[s], u=0.02, tries=1)
            at_end = False
            if not got:
                got = b.on_wall(st, 0.9, 0.9, 2.0, sides=[s], u=length, tries=1)
                at_end = True
            if got:
                break
        if got:
            sh = b.pick("shower")
            side_x, front = ((0.0, 0.015), (0.4, 0.9)) if at_end else ((0.885, 0.9), (0.0, 0.5))
            b.add("shower", [(box(0, 0, 0, 0.9, 0.9, 0.08), (236, 236, 236)),
                             (box(side_x[0], 0, 0.08, side_x[1], 0.9, 2.0), sh.rgb),
                             (box(front[0], 0.885, 0.08, front[1], 0.9, 2.0), sh.rgb),
                             (cyl(0.45, 0.03, 0.08, 1.95, 0.012, 8), METAL), (cyl(0.45, 0.12, 1.9, 1.94, 0.09), METAL),
                             (box(0.44, 0.02, 1.9, 0.46, 0.12, 1.95), METAL)], got[1], ri, sh)
    # toilet
    got = b.on_wall(st, 0.42, 0.7, 0.8, tries=80)
    if got:
        ts = b.pick("toilet")
        b.add("toilet", [(box(0.01, 0.0, 0.4, 0.41, 0.18, 0.8), ts.rgb), (cyl(0.21, 0.38, 0.0, 0.4, 0.19, 20), ts.rgb),
                         (cyl(0.21, 0.38, 0.39, 0.43, 0.21, 20), ts.rgb), (box(0.11, 0.1, 0.0, 0.31, 0.3, 0.4), ts.rgb)],
              got[1], ri, ts)
    # washbasin on a vanity cabinet, mirror above
    vw = b.u(0.6, 0.8)
    got = b.on_wall(st, vw, 0.46, 0.9, tries=80)
    if got:
        side, f = got
        vs = b.pick("vanity")
        b.add("vanity", cabinet_parts(vs, vw, 0.46, 0.8, 0.02, 2), f, ri, vs)
        ss = b.pick("sink")
        x0, x1, y0, y1 = vw / 2 - 0.24, vw / 2 + 0.24, 0.06, 0.42
        b.add("sink", [(box(x0, y0, 0.82, x1, y1, 0.84), ss.rgb), (box(x0, y0, 0.82, x0 + 0.02, y1, 0.92), ss.rgb),
                       (box(x1 - 0.02, y0, 0.82, x1, y1, 0.92), ss.rgb), (box(x0, y0, 0.82, x1, y0 + 0.02, 0.92), ss.rgb),
                       (box(x0, y1 - 0.02, 0.82, x1, y1, 0.92), ss.rgb),
                       (cyl(vw / 2, 0.035, 0.9, 1.08, 0.014, 8), METAL)], f, ri, ss)
        u_v = st.wall_occ[side][-1][0]
        ms = b.pick("mirror")
        got2 = b.mounted(st, vw - 0.1, 1.15, 1.85, sides=[side], u=u_v + 0.05)
        if got2:
            mw = vw - 0.1
            if ms.caption.startswith("a round"):
                parts = [(cyl_y(mw / 2, 0.005, 0.025, 1.5, min(mw, 0.6) / 2, 24), ms.rgb)]
            else:
                parts = [(box(0, 0.005, 1.15, mw, 0.025, 1.85), ms.rgb)]
            b.add("mirror", parts, got2[1], ri, ms)
    # towel on a rail
    got = b.mounted(st, 0.6, 0.55, 1.2, tries=80)
    if got:
        rail = STYLES["misc"][0]
        b.add("misc", [(cyl_x(0, 0.6, 0.08, 1.1, 0.012), rail.rgb), (box(0.02, 0.0, 1.09, 0.05, 0.08, 1.11), rail.rgb),
                       (box(0.55, 0.0, 1.09, 0.58, 0.08, 1.11), rail.rgb)], got[1], ri, rail)
        tw = b.pick("towel")
        b.add("towel", [(box(0.08, 0.095, 0.62, 0.52, 0.11, 1.1), tw.rgb), (box(0.08, 0.05, 0.8, 0.52, 0.065, 1.1), tw.rgb),
                        (box(0.08, 0.05, 1.095, 0.52, 0.11, 1.125), tw.rgb)], got[1], ri, tw)
    if b.chance():
        got = b.on_wall(st, 0.6, 0.6, 0.86)
        if got:
            wm = STYLES["washing_machine"][0]
            b.add("washing_machine", [(box(0, 0, 0, 0.6, 0.6, 0.85), wm.rgb), (cyl_y(0.3, 0.6, 0.62, 0.42, 0.18), wm.rgb2)],
                  got[1], ri, wm)
    if b.chance():
        fr = b.free(st, 0.4, 0.4, 0.45, margin=0.1)
        if fr:
            ss = STYLES["stool"][2]
            b.add("stool", stool_parts(ss, 0.45, 0.16), fr, ri, ss)
    _ceiling_lamp(b, st)
    _window_dressing(b, st, "blinds")


def _furnish_office(b: _Builder, st: _RoomState) -> None:
    ri = [st.room.index]
    dw, dd = b.u(1.2, 1.5), 0.7
    sides = sorted(SIDES, key=lambda s: -sum(1 for w in st.windows if w[0] == s))
    got = None
    for s in sides:
        got = b.on_wall(st, dw, dd + 0.6, 0.76, sides=[s], tries=30)  # desk plus room for the chair
        if got:
            break
    if got:
        side, f = got
        ds = b.pick("desk")
        b.add("desk", table_parts(ds, dw, dd, 0.76), f, ri, ds)
        ms = b.pick("monitor")
        x0 = dw / 2 - 0.3
        b.add("monitor", [(box(x0, 0.12, 0.88, x0 + 0.6, 0.15, 1.24), ms.rgb),
                          (box(dw / 2 - 0.03, 0.15, 0.76, dw / 2 + 0.03, 0.18, 0.92), ms.rgb2),
                          (box(dw / 2 - 0.12, 0.1, 0.76, dw / 2 + 0.12, 0.26, 0.78), ms.rgb2)], f, ri, ms)
        ls = b.pick("desk_lamp")
        b.add("desk_lamp", desk_lamp_parts(ls, 0.76), f.then(dw - 0.25, 0.05), ri, ls)
        cs_ = b.pick("office_chair")
        b.add("office_chair", office_chair_parts(cs_), f.then(dw / 2 + 0.3, dd + 0.55, 180), ri, cs_)
    _shelving(b, st)
    got = b.on_wall(st, 0.45, 0.6, 1.3)
    if got:
        fc = STYLES["filing_cabinet"][0]
        b.add("filing_cabinet", cabinet_parts(fc, 0.45, 0.6, 1.3, 0.0, 3), got[1], ri, fc)
    bw = b.u(1.0, 1.5)
    got = b.mounted(st, bw, 0.9, 1.8)
    if got:
        bs = b.pick("board_panel")
        b.add("board_panel", [(box(0, 0.005, 0.9, bw, 0.03, 1.8), bs.rgb), (box(0.1, 0.0, 0.86, bw - 0.1, 0.08, 0.9),
                                                                            (160, 160, 164))], got[1], ri, bs)
    if b.chance():
        gs = b.pick("gym_equipment")
        if gs.caption.startswith("a black exercise"):
            fr = b.free(st, 0.5, 1.1, 1.2, margin=0.2)
            if fr:
                b.add("gym_equipment", [(box(0.05, 0.1, 0, 0.45, 0.16, 0.05), gs.rgb), (box(0.05, 0.94, 0, 0.45, 1.0, 0.05), gs.rgb),
                                        (box(0.22, 0.1, 0.04, 0.28, 1.0, 0.1), gs.rgb),
                                        (cyl_x(0.2, 0.3, 0.85, 0.35, 0.25, 20), gs.rgb2),
                                        (box(0.22, 0.3, 0.05, 0.28, 0.36, 0.95), gs.rgb), (box(0.15, 0.25, 0.92, 0.35, 0.45, 0.98), gs.rgb),
                                        (box(0.22, 0.82, 0.05, 0.28, 0.88, 1.15), gs.rgb), (box(0.05, 0.84, 1.1, 0.45, 0.9, 1.14), gs.rgb)],
                      fr, ri, gs)
        else:
            got = b.on_wall(st, 0.9, 0.45, 0.8)
            if got:
                parts = [(box(0.0, 0.0, 0, 0.04, 0.45, 0.8), gs.rgb), (box(0.86, 0, 0, 0.9, 0.45, 0.8), gs.rgb),
                         (box(0, 0.1, 0.4, 0.9, 0.35, 0.44), gs.rgb), (box(0, 0.1, 0.7, 0.9, 0.35, 0.74), gs.rgb)]
                for z in (0.44, 0.74):
                    for x in (0.1, 0.35, 0.6):
                        parts += [(cyl_x(x, x + 0.2, 0.22, z + 0.06, 0.06, 12), gs.rgb2)]
                b.add("gym_equipment", parts, got[1], ri, gs)
    _plant(b, st, big=b.chance())
    _picture(b, st)
    _ceiling_lamp(b, st)
    _window_dressing(b, st, "either")


FURNISH = {"living": _furnish_living, "kitchen": _furnish_kitchen, "bedroom": _furnish_bedroom,
           "bathroom": _furnish_bathroom, "office": _furnish_office}


def make_house(seed: int, *, name: str | None = None, kind: str = "house", params: SimParams | None = None) -> House:
    """Build a seeded procedural house.

    ``kind="house"``: five rooms (living room, kitchen, bedroom, bathroom, office) of at least
    ``params.min_floor_area_m2`` in total; ``kind="one-room"``: a single furnished living room.
    The same seed and parameters give the same house.
    """
    from ..errors import LSMError

    if kind not in ("house", "one-room"):
        raise LSMError(f"unknown house kind {kind!r}; expected 'house' or 'one-room'", field="kind")
    p = params or SimParams()
    b = _Builder(int(seed), p)
    W, D, rooms = _layout(b, kind)
    walls = _walls_of(rooms)
    _openings(b, rooms, walls)
    _structure(b, rooms, walls, W, D)
    for r in rooms:
        st = _RoomState(r, walls, p.window_sill_m if r.kind != "bathroom" else 1.4, p.ceiling_height_m)
        FURNISH[r.kind](b, st)
    return House(name or f"house{int(seed):02d}", int(seed), kind, W, D, p.ceiling_height_m, rooms, walls, b.objects)
