"""Shared fixtures. Test data is made here or by the sample generator; nothing is downloaded."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
# Per-user caches (the dashboard's eval cache, generated tokens) go to a folder of this test run, never
# into the user's ~/.cache; the compiled kernels keep their usual cache so they are built once.
if "LSM_CACHE_DIR" not in os.environ:
    from backend.userdirs import user_cache_dir  # noqa: E402

    os.environ["LSM_CACHE_DIR"] = str(user_cache_dir())
import atexit  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402

os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="lsm-test-cache-")
atexit.register(shutil.rmtree, os.environ["XDG_CACHE_HOME"], True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from backend import LatentMap, MapMeta  # noqa: E402


@pytest.fixture(scope="session")
def minilm():
    from backend.encoders import get_encoder

    return get_encoder("minilm")


@pytest.fixture(scope="session")
def samples(tmp_path_factory):
    """Two small SIMULATED houses, both simulated methods, at 0.2 m (the sample generator): two maps per
    method, so there are W2 pairs. Made once per run; tests read it and write elsewhere."""
    from backend.samples import generate_samples

    out = tmp_path_factory.mktemp("samples")
    generate_samples(out, houses=2, cell_size=0.2, seed=0)
    return out


def labelled_map(encoder, labels=("sofa", "toilet", "wall"), *, n=600, shape=(12, 12, 8), noise=0.05,
                 seed=0, dtype=np.float16, scale=14.3) -> LatentMap:
    """A map whose voxel features are real text embeddings of their GT label name plus noise."""
    from backend.encoders import embed_texts
    from backend.labels import mpcat40

    rng = np.random.default_rng(seed)
    t = embed_texts(encoder, list(labels))
    which = rng.integers(0, len(labels), n)
    f = t[which] + noise * rng.standard_normal((n, t.shape[1])).astype(np.float32)
    f *= scale * rng.uniform(0.2, 1.0, (n, 1)).astype(np.float32)
    cells = rng.choice(int(np.prod(shape)), n, replace=False)
    idx = np.stack(np.unravel_index(cells, shape), 1)
    ids = np.array([mpcat40().id_of(x) for x in labels])[which]
    return LatentMap(idx, f.astype(dtype), 0.05, labels=ids, rgb=rng.integers(0, 255, (n, 3)),
                     meta=MapMeta(method="test", encoder=encoder.id, scene="unit"))


@pytest.fixture
def small_map(minilm):
    return labelled_map(minilm)
