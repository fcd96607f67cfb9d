"""Label sets (mpcat40 by default) and text templates shipped as data."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

from .errors import LSMError

VOID = 0
UNLABELED = 41


@dataclass(frozen=True)
class LabelSet:
    """An indexed label set: ``names[i]`` is the raw spelling of label id ``i``."""

    name: str
    names: tuple[str, ...]
    colors: tuple[str, ...]
    excluded: tuple[int, ...] = (VOID, UNLABELED)

    def __len__(self) -> int:
        return len(self.names)

    @property
    def query_ids(self) -> list[int]:
        """Ids that are real classes (everything but void/unlabeled)."""
        return [i for i in range(len(self.names)) if i not in self.excluded]

    def id_of(self, name: str) -> int:
        """Label id of a raw or readable name ("chest_of_drawers" or "chest of drawers")."""
        key = _norm(name)
        for i, n in enumerate(self.names):
            if _norm(n) == key:
                return i
        raise LSMError(f"unknown label {name!r}; expected one of the {self.name} names "
                       f"(e.g. {', '.join(self.names[1:6])}, ...)", field="label")

    def find(self, name: str) -> int | None:
        try:
            return self.id_of(name)
        except LSMError:
            return None

    def readable(self, i: int) -> str:
        return readable(self.names[i])

    def counts(self, ids: np.ndarray) -> dict[str, int]:
        """Number of voxels per label name, for the labels present, in id order.

        Raises:
            LSMError: an id outside the label set.
        """
        ids = np.asarray(ids).astype(np.int64, copy=False).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= len(self)):
            raise LSMError(f"ids must be in 0..{len(self) - 1} ({self.name}), got {int(ids.min())}..{int(ids.max())}",
                           field="labels")
        cnt = np.bincount(ids, minlength=len(self))
        return {self.names[i]: int(c) for i, c in enumerate(cnt) if c}

    def colors_rgb(self) -> np.ndarray:
        """(L, 3) uint8 colours."""
        return np.array([[int(c[1:3], 16), int(c[3:5], 16), int(c[5:7], 16)] for c in self.colors],
                        dtype=np.uint8)


def _norm(name: str) -> str:
    return " ".join(name.strip().lower().replace("_", " ").split())


def readable(name: str) -> str:
    """The form a label is embedded in: underscores become spaces."""
    return name.replace("_", " ")


@lru_cache(maxsize=None)
def mpcat40() -> LabelSet:
    text = resources.files("backend").joinpath("data/mpcat40.tsv").read_text()
    names, colors = [], []
    for k, line in enumerate(text.strip().splitlines()[1:]):
        idx, name, color = line.split("\t")
        assert int(idx) == k
        names.append(name)
        colors.append(color)
    return LabelSet("mpcat40", tuple(names), tuple(colors))


# The candidate label sets of the query modes (methods.md §2.2, §2.3), by name: ``mpcat40`` the 40
# classes wall..misc (the paper), ``mpcat40+void`` all 42 ids (the reference code's segmentation
# argmax), ``mp3dcat38`` the 38 names wall..clothes (the reference code's VLMaps benchmark: VLMaps'
# category list runs void..objects and the benchmark takes its [1:-1]).
CANDIDATE_SETS = ("mpcat40", "mpcat40+void", "mp3dcat38")
MP3DCAT38_LAST = "clothes"


def candidate_ids(ls: LabelSet, candidates: str = "mpcat40") -> list[int]:
    """The label ids of the candidate set ``candidates`` of ``ls`` (see :data:`CANDIDATE_SETS`)."""
    if candidates == "mpcat40":
        return ls.query_ids
    if candidates == "mpcat40+void":
        return list(range(len(ls)))
    if candidates == "mp3dcat38":
        return list(range(1, ls.id_of(MP3DCAT38_LAST) + 1))
    raise LSMError(f"unknown candidate set {candidates!r}; expected one of {', '.join(CANDIDATE_SETS)}",
                   field="candidates")


def get_label_set(name: str) -> LabelSet:
    if name == "mpcat40":
        return mpcat40()
    raise LSMError(f"unknown label set {name!r}; expected 'mpcat40'", field="label_set")


@lru_cache(maxsize=None)
def template_sets() -> dict[str, tuple[str, ...]]:
    vl = resources.files("backend").joinpath("data/vlmaps_templates.txt").read_text()
    vlmaps = tuple(t for t in (ln.strip() for ln in vl.splitlines()) if t)
    return {"none": ("{}",), "openscene": ("a {} in a scene",), "vlmaps": vlmaps}


def get_templates(name: str) -> tuple[str, ...]:
    sets = template_sets()
    if name not in sets:
        raise LSMError(f"unknown template set {name!r}; expected one of {', '.join(sets)}",
                       field="templates")
    return sets[name]
