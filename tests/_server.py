"""Test helpers: a small labelled room map made from real minilm embeddings, and a running dashboard.

The room (6 m x 4 m at 0.1 m, about 10k voxels) has a floor, walls and furniture; every voxel's
feature is the bundled encoder's embedding of its label name plus Gaussian noise, so queries
behave like on a real (if easy) map. Two "methods" differ in noise level.
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

ROOM_OBJECTS = [
    # label, instance, (x0, y0, z0), (x1, y1, z1) in metres
    ("sofa", 1, (0.3, 0.3, 0.0), (2.3, 1.2, 0.9)),
    ("table", 2, (2.8, 1.6, 0.0), (4.0, 2.6, 0.75)),
    ("chair", 3, (2.9, 0.9, 0.0), (3.4, 1.4, 0.9)),
    ("chair", 4, (3.5, 2.8, 0.0), (4.0, 3.3, 0.9)),
    ("bed", 5, (4.3, 0.3, 0.0), (5.8, 2.3, 0.6)),
    ("cabinet", 6, (0.2, 3.2, 0.0), (1.4, 3.8, 1.6)),
    ("tv_monitor", 7, (1.8, 3.75, 1.0), (3.0, 3.85, 1.7)),
    ("plant", 8, (5.2, 3.2, 0.0), (5.7, 3.7, 1.1)),
    ("cushion", 9, (0.5, 0.4, 0.5), (1.0, 0.6, 0.95)),
]


def _box_shell(lo, hi, cell):
    lo_i = np.floor(np.asarray(lo) / cell).astype(int)
    hi_i = np.maximum(np.ceil(np.asarray(hi) / cell).astype(int) - 1, lo_i)
    g = np.stack(np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(lo_i, hi_i)], indexing="ij"), -1).reshape(-1, 3)
    on = np.zeros(len(g), bool)
    for k in range(3):
        on |= (g[:, k] == lo_i[k]) | (g[:, k] == hi_i[k])
    return g[on]


def room_arrays(cell: float = 0.1):
    from backend.labels import mpcat40

    ls = mpcat40()
    W, D, H = 6.0, 4.0, 2.4
    nx, ny, nz = int(round(W / cell)), int(round(D / cell)), int(round(H / cell))
    vox: dict[tuple, tuple[int, int]] = {}
    fx, fy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    for x, y in zip(fx.ravel(), fy.ravel()):
        vox[(x, y, 0)] = (ls.id_of("floor"), 100)
    for z in range(1, nz):
        for x in range(nx):
            for y in (0, ny - 1):
                vox[(x, y, z)] = (ls.id_of("wall"), 101 + (y > 0))
        for y in range(ny):
            for x in (0, nx - 1):
                vox[(x, y, z)] = (ls.id_of("wall"), 103 + (x > 0))
    for name, inst, lo, hi in ROOM_OBJECTS:
        for g in _box_shell(lo, hi, cell):
            g = (int(g[0]), int(g[1]), max(int(g[2]), 1))
            vox[g] = (ls.id_of(name), inst)
    keys = sorted(vox)
    idx = np.array(keys, np.int32)
    labels = np.array([vox[k][0] for k in keys], np.int16)
    inst = np.array([vox[k][1] for k in keys], np.int32)
    # a few unlabeled voxels (excluded from evaluation)
    labels[::97] = 41
    return idx, labels, inst


def make_room_map(path: str | Path, *, method: str = "room-sim-a", noise: float = 3.0, seed: int = 0,
                  cell: float = 0.1, scene: str = "room01") -> Path:
    """Write a small labelled room map (real minilm label embeddings + noise) to ``path``."""
    from backend.encoders import embed_texts, get_encoder
    from backend.io import write_map
    from backend.labels import mpcat40
    from backend.latent_map import LatentMap, MapMeta

    ls = mpcat40()
    idx, labels, inst = room_arrays(cell)
    enc = get_encoder("minilm")
    names = [ls.names[i] if i not in (0, 41) else "object" for i in range(len(ls))]
    table = embed_texts(enc, names, "none")
    rng = np.random.default_rng(seed)
    f = table[labels.astype(int)] + noise * rng.standard_normal((len(labels), table.shape[1])).astype(np.float32) \
        / np.sqrt(table.shape[1])
    f *= rng.uniform(0.5, 2.0, (len(labels), 1)).astype(np.float32)
    rgb = np.clip(ls.colors_rgb()[labels.astype(int)].astype(int) + rng.integers(-20, 21, (len(labels), 3)), 0, 255)
    m = LatentMap(idx, f.astype(np.float16), cell, np.zeros(3), labels, inst, rgb.astype(np.uint8), None,
                  MapMeta(method=method, encoder="minilm", scene=scene, simulated=True,
                          extra={"made_by": "tests/_server.py"}))
    return write_map(m, path)


def make_room_set(folder: str | Path) -> list[Path]:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return [make_room_map(folder / "room01_sim-a.lsm.h5", method="room-sim-a", noise=3.0, seed=0),
            make_room_map(folder / "room01_sim-b.lsm.h5", method="room-sim-b", noise=4.0, seed=1)]


@contextlib.contextmanager
def running_dashboard(maps, **kwargs):
    """A real dashboard (uvicorn on a free 127.0.0.1 port + viser) for the duration of the block."""
    from app.server.runner import Dashboard

    dash = Dashboard(maps, host="127.0.0.1", port=0, **kwargs)
    dash.start()
    try:
        yield dash
    finally:
        dash.stop()


# the paper's evaluation restricted to one mode and one coarser cell size, to keep the tests fast
LIGHT_EVAL = {"modes": ("threshold",), "resolutions": (0.2,)}


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    """The two room maps of :func:`make_room_set`, made once per test module."""
    return make_room_set(tmp_path_factory.mktemp("maps"))


@pytest.fixture(scope="module")
def dash(maps, tmp_path_factory):
    """A running dashboard on :func:`maps`, its encoder loaded (it loads in the background at start-up)."""
    with running_dashboard([maps[0].parent], export_dir=tmp_path_factory.mktemp("exports"),
                           eval_options=LIGHT_EVAL) as d:
        t0 = time.time()
        while not httpx.get(d.url + "api/status", timeout=60).json()["ready"]:
            assert time.time() - t0 < 120, "encoder never became ready"
            time.sleep(0.2)
        yield d


def session_headers(sid: str | None = None) -> dict:
    """The header of one browser tab (a fresh session id unless ``sid`` is given)."""
    import uuid

    return {"X-LSM-Session": sid or uuid.uuid4().hex}


def viser_frame(raw: bytes) -> list[dict]:
    """The messages of one frame viser sends a client (zstd-compressed msgpack; binary buffers appended)."""
    import msgspec
    import zstandard

    n, nc = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    inner = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(raw[16:16 + nc], max_output_size=n))
    return list(inner["messages"])


class ViewerClient:
    """A stand-in for a tab's 3D view: a websocket on the dashboard's viewer proxy at ``path``
    (e.g. ``/viewer/s/<sid>``) that reports a camera (viser counts a client as connected only
    then) and keeps every frame it receives."""

    def __init__(self, base_url: str, path: str, *, position=(3.0, -3.0, 3.0), look_at=(0.0, 0.0, 0.0)) -> None:
        import threading

        import viser
        import websockets.sync.client

        url = base_url.replace("http://", "ws://").rstrip("/") + path
        self.ws = websockets.sync.client.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                                                 open_timeout=20)
        self.frames: list[bytes] = []
        self._lock = threading.Lock()
        self._stop = False
        self.send_camera(position, look_at)
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def send_camera(self, position, look_at, *, up=(0.0, 0.0, 1.0), fov=1.2, width=640, height=480) -> None:
        import msgspec
        from viser import _messages

        m = _messages.ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=tuple(map(float, position)), fov=fov,
                                          near=0.01, far=1000.0, image_height=height, image_width=width,
                                          look_at=tuple(map(float, look_at)), up_direction=tuple(map(float, up)))
        self.ws.send(msgspec.msgpack.encode(m.as_serializable_dict()))

    def _run(self) -> None:
        while not self._stop:
            try:
                raw = self.ws.recv(timeout=0.3)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed
                return
            with self._lock:
                self.frames.append(raw)

    def raw(self) -> list[bytes]:
        with self._lock:
            return list(self.frames)

    def messages(self) -> list[dict]:
        return [m for raw in self.raw() for m in viser_frame(raw)]

    def has_bytes(self, data: bytes) -> bool:
        """Whether some frame carries ``data`` (e.g. a colour array's bytes, sent raw)."""
        return any(data in raw for raw in self.raw())

    def close(self) -> None:
        self._stop = True
        self.ws.close()


CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--enable-unsafe-swiftshader"]
