"""`lsm eval --executor ray` (issue 13, docs/cluster.md) against the local executor on two small
sample houses: the same files with the same tables, a worker killed mid-run changes nothing, a map
a worker cannot open is reported, and the local path never imports Ray.

One Ray for the module (2 CPUs, no dashboard, a small object store), shut down at the end."""

from __future__ import annotations

import csv
import gzip
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from app.cli import main
from backend.errors import LSMError
from backend.evaluation import evaluate
from backend.io import find_maps, read_map
from backend.io.probe import probe

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--modes", "segmentation,threshold", "--resolutions", "0.2,0.4", "--no-figures", "--quiet"]


@pytest.fixture(scope="module")
def ray_local():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=300 * 2**20, log_to_driver=False,
             configure_logging=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def local_out(samples, tmp_path_factory) -> Path:
    """The local executor's files, from a fresh process as Ray's workers are: in this process earlier
    tests embedded the same texts in other batches, and a cached text embedding differs in its last bits
    with its batch (AP and thresholds then move by ~1e-7 relative; counts do not)."""
    out = tmp_path_factory.mktemp("local") / "res"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-m", "app.cli", "eval", str(samples), "--out", str(out), "--jobs", "2",
                        *ARGS], capture_output=True, text=True, env=env, cwd=str(ROOT), timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    return out


def _table(path: Path) -> list[list[str]]:
    opener = gzip.open if path.name.endswith(".gz") else open
    with opener(path, "rt", newline="") as fh:
        return list(csv.reader(fh))


def _same_cell(a: str, b: str) -> bool:
    if a == b:
        return True
    try:
        x, y = float(a), float(b)
    except ValueError:
        return False
    return (math.isnan(x) and math.isnan(y)) or abs(x - y) <= 1e-9 * max(abs(x), abs(y))


def _same_json(a, b, path="") -> None:
    if isinstance(a, dict):
        assert sorted(a) == sorted(b), path
        for k in a:
            if path == "" and k in ("timings", "versions"):
                continue
            _same_json(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for k, (x, y) in enumerate(zip(a, b)):
            _same_json(x, y, f"{path}[{k}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert abs(a - b) <= 1e-9 * max(abs(a), abs(b)), path
    else:
        assert a == b, path


def assert_same_output(a: Path, b: Path) -> None:
    """Same files; every table with the same rows and columns (floats within 1e-9 relative);
    summary.json the same but for its timings and versions."""
    fa = sorted(p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file())
    fb = sorted(p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file())
    assert fa == fb
    tables = [f for f in fa if f.endswith((".csv", ".csv.gz"))]
    assert len(tables) == 6
    for f in tables:
        ta, tb = _table(a / f), _table(b / f)
        assert len(ta) == len(tb) and len(ta) > 1, f
        for ra, rb in zip(ta, tb):
            assert len(ra) == len(rb) and all(_same_cell(x, y) for x, y in zip(ra, rb)), (f, ra, rb)
    _same_json(json.loads((a / "summary.json").read_text()), json.loads((b / "summary.json").read_text()))


def test_cli_ray_writes_the_local_executors_files(ray_local, samples, local_out, tmp_path):
    out = tmp_path / "res"
    assert main(["eval", str(samples), "--out", str(out), "--executor", "ray", *ARGS]) == 0
    assert_same_output(local_out, out)
    pairs = _table(out / "inter_pairs.csv.gz")
    assert len(pairs) - 1 > 1000  # both groups have their cross-map W2 pairs
    assert ray_local.is_initialized()  # a Ray the run did not start is left running


def _our_workers(prefix: str) -> list[psutil.Process]:
    """Ray worker processes of this test's Ray (descendants of this process) running a task ``prefix``."""
    out = []
    for p in psutil.Process(os.getpid()).children(recursive=True):
        try:
            if p.name().startswith(prefix) or " ".join(p.cmdline()).startswith(prefix):
                out.append(p)
        except psutil.Error:
            pass
    return out


def test_a_worker_killed_mid_run_is_retried_and_the_tables_are_complete_and_equal(ray_local, samples, local_out,
                                                                                   tmp_path):
    from backend.evaluation import write_results
    from backend.evaluation.executors import RayExecutor

    maps = [read_map(probe(p), mmap=True) for p in find_maps([samples])]
    killed: list[str] = []
    fractions: list[float] = []
    partials: list[dict] = []
    stop = threading.Event()

    def killer() -> None:  # SIGKILL the first worker seen running a sets task, and the first running a W2 block
        todo = ["ray::lsm-sets", "ray::lsm-w2"]
        while todo and not stop.is_set():
            for prefix in list(todo):
                procs = _our_workers(prefix)
                if procs:
                    procs[0].send_signal(signal.SIGKILL)
                    killed.append(prefix)
                    todo.remove(prefix)
            time.sleep(0.02)

    def progress(f: float, msg: str):
        fractions.append(f)
        return True

    watcher = threading.Thread(target=killer, daemon=True)
    watcher.start()
    ex = RayExecutor(partial_seconds=0.0, max_retries=3)
    try:
        res = evaluate(maps, modes=["segmentation", "threshold"], resolutions=[0.2, 0.4], executor=ex,
                       progress=progress, partial=partials.append)
    finally:
        stop.set()
        watcher.join()
    # a sets task's worker and a W2 block's worker were killed while they ran, and their tasks retried
    assert "ray::lsm-sets" in killed and "ray::lsm-w2" in killed
    out = tmp_path / "res"
    write_results(res, out)
    local = tmp_path / "local"
    local.mkdir()
    for f in local_out.iterdir():
        if f.name != "report.html":
            (local / f.name).write_bytes(f.read_bytes())
    assert_same_output(local, out)
    # the bar only moves forward and ends full; the W2 tables were streamed in before the end
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    w2 = [p for p in partials if p["stage"] == "w2"]
    assert len(w2) >= 3 and w2[-1].get("final")
    sizes = [len(p["inter_pairs"]["w2"]) for p in w2]
    assert sizes == sorted(sizes) and 0 < sizes[0] < sizes[-1] == len(res.inter_pairs["w2"])
    assert sum(ex.nodes.values()) > len(maps)  # the pairs ran as several blocks


def test_a_cancelled_run_stops_its_tasks(ray_local, samples):
    from backend.errors import Cancelled

    maps = [read_map(probe(p), mmap=True) for p in find_maps([samples])]
    calls = []

    def progress(f: float, msg: str):
        calls.append(msg)
        return len(calls) < 3  # cancel while the sets tasks run (2 CPUs, 4 maps)

    with pytest.raises(Cancelled):
        evaluate(maps, modes=["segmentation"], resolutions=[0.2], executor="ray", progress=progress)
    t = time.monotonic()
    while _our_workers("ray::lsm-") and time.monotonic() - t < 20:
        time.sleep(0.1)
    assert not _our_workers("ray::lsm-")  # no task of the run is left running


def test_a_map_a_worker_cannot_open_is_reported(ray_local, samples, tmp_path):
    src = find_maps([samples])[:2]
    paths = []
    for p in src:
        q = tmp_path / Path(p).name
        q.write_bytes(Path(p).read_bytes())
        paths.append(q)
    maps = [read_map(probe(p), mmap=True) for p in paths]
    paths[1].unlink()  # the driver still has it mapped; a worker opens it by path
    with pytest.raises(LSMError) as e:
        evaluate(maps, modes=["segmentation"], resolutions=[0.2], executor="ray")
    assert str(paths[1]) in str(e.value) and "not on this Ray node" in str(e.value)
    assert ray_local.is_initialized()


def test_the_local_path_and_lsm_info_never_import_ray(samples, tmp_path):
    first = str(find_maps([samples])[0])
    code = ("import sys; from app.cli import main; "
            f"assert main(['info', {first!r}]) == 0; "
            f"assert main(['eval', {first!r}, '--out', {str(tmp_path / 'res')!r}, '--modes', 'segmentation', "
            "'--resolutions', '0.2', '--no-figures', '--quiet']) == 0; "
            "assert 'ray' not in sys.modules, 'ray was imported'; "
            f"sys.exit(main(['eval', {first!r}, '--out', {str(tmp_path / 'x')!r}, '--address', 'auto', '--quiet']))")
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr[-2000:]  # the local run passed its asserts; --address alone is refused
    assert "--address needs --executor ray" in r.stderr
    assert (tmp_path / "res" / "inter_summary.csv").exists() and not (tmp_path / "x").exists()
