"""The distinctness panels arrive progressively (issue 9): an evaluation's partial tables come
before its final ones and end equal to them and to a plain run's, its progress only grows, the
dashboard's worker announces the intra tables before the W2 pairs are done, and the panels' status
shows the intra figure while the rest is pending."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from backend.evaluation import evaluate, summary_dict
from backend.evaluation.run import Plan, _with_eta
from backend.io import find_maps, read_map
from backend.metrics import all_pairs_w2, fit_gaussian

REPO = Path(__file__).resolve().parents[1]
OPTIONS = {"modes": ("segmentation",), "resolutions": (0.2, 0.4)}


def _maps(folder: Path):
    return [read_map(p, mmap=True) for p in find_maps([folder])]


def _tables(doc: dict) -> dict:
    """The result tables of a summary (timings and versions differ between runs)."""
    return {k: v for k, v in doc.items() if k not in ("timings", "versions")}


def test_partial_tables_come_first_and_end_equal_to_a_plain_run(samples):
    events: list = []
    res = evaluate(_maps(samples), jobs=2, progress=lambda f, msg: events.append(("progress", f, msg)),
                   partial=lambda t: events.append(("partial", t)), **OPTIONS)
    parts = [e[1] for e in events if e[0] == "partial"]
    assert [p["stage"] for p in parts][0] == "sets" and parts[-1]["stage"] == "w2" and parts[-1]["final"]
    assert set(parts[0]) == {"stage", "intra"} and parts[0]["intra"] == res.intra
    # the intra tables are out before any W2 pair is computed, the W2 tables before any query runs
    first_w2 = next(i for i, e in enumerate(events) if e[0] == "progress" and "W2 pairs" in e[2])
    first_query = next(i for i, e in enumerate(events) if e[0] == "progress" and e[2].startswith("queries"))
    assert events.index(("partial", parts[0])) < first_w2 < events.index(("partial", parts[-1])) < first_query
    final = parts[-1]
    assert final["inter_summary"] == res.inter_summary
    for c, v in res.inter_pairs.items():
        assert np.array_equal(final["inter_pairs"][c], v), c
    assert len(res.inter_pairs["w2"]) > 0
    # the progress only grows and ends at 1
    fr = [e[1] for e in events if e[0] == "progress"]
    assert all(b >= a for a, b in zip(fr, fr[1:])) and fr[-1] == 1.0
    # the same tables as a plain run (one thread, no partial callback)
    plain = evaluate(_maps(samples), jobs=1, **OPTIONS)
    assert _tables(summary_dict(res)) == _tables(summary_dict(plain))


def test_all_pairs_partials_are_the_final_pairs_of_the_sets_done():
    rng = np.random.default_rng(0)
    fits = [fit_gaussian(rng.standard_normal((n, 12)) + k % 3) for k, n in enumerate([5, 30, 8, 40, 3, 25, 9, 14])]
    groups = [0, 0, 1, 1, 2, 2, 3, 3]
    got = []
    I, J, W = all_pairs_w2(fits, groups, partial=lambda *a: got.append(a), partial_seconds=0.0)
    final = {(i, j): w for i, j, w in zip(I.tolist(), J.tolist(), W.tolist())}
    assert len(got) == len(fits) - 1  # one per finished set but the last (the return value is the last)
    sizes = [len(g[2]) for g in got]
    assert sizes == sorted(sizes) and sizes[0] < len(W)  # (the last group's sets have no partners left)
    for pi, pj, pw in got:
        keys = list(zip(pi.tolist(), pj.tolist()))
        assert keys == sorted(keys)  # the order of the final result
        assert all(final[k] == w for k, w in zip(keys, pw.tolist()))  # the same values, bit for bit


def test_plan_only_moves_forward_and_estimates_the_time_left():
    seen = []
    plan = Plan(lambda f, msg: seen.append((f, msg)), {"a": 1.0, "b": 3.0}, items={"a": 2})
    ops = [("a", 0, 0.5), ("a", 1, 0.5), ("a", 0, 0.2), ("b", None, 0.5), ("b", None, 0.1), ("a", 1, 1.0)]
    for name, key, f in ops:  # threads may report late or out of order: a lower value never lowers the bar
        plan.stage(name, key)(f, name)
    fr = [f for f, _ in seen]
    assert all(b >= a for a, b in zip(fr, fr[1:]))
    assert fr[-1] == pytest.approx((0.75 * 1 + 0.5 * 3) / 4)
    threads = [threading.Thread(target=lambda k=k: [plan.stage("b", None)(x / 100) for x in range(k, 101, 4)])
               for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    plan.finish("a")
    fr = [f for f, _ in seen]
    assert all(b >= a for a, b in zip(fr, fr[1:])) and fr[-1] == 1.0
    assert _with_eta("W2", 1 / 3, 60.0) == "W2 · about 2 min left"
    assert _with_eta("", 0.5, 40.0) == "about 40 s left"
    assert _with_eta("W2", 0.01, 60.0) == "W2"  # too early to tell


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1",
            "PYTHONPATH": str(REPO)}


def _worker(maps, out: Path, pdir: Path) -> list[str]:
    env = _env()
    cmd = [sys.executable, "-m", "app.services.evalworker", "--out", str(out), "--partial", str(pdir),
           "--options", json.dumps({"preset": "paper", **OPTIONS}, default=list), "--nice", "0"]
    p = subprocess.run(cmd + [str(m) for m in maps], capture_output=True, text=True, env=env, cwd=str(REPO),
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout.splitlines()


def test_worker_streams_partial_tables_and_writes_what_lsm_eval_writes(samples, tmp_path):
    pdir = tmp_path / "partial"
    pdir.mkdir()
    lines = _worker(find_maps([samples]), tmp_path / "worker", pdir)
    assert lines[-1] == "DONE"
    fr = [float(x.split()[1]) for x in lines if x.startswith("PROGRESS ")]
    assert all(b >= a for a, b in zip(fr, fr[1:]))
    part = [i for i, x in enumerate(lines) if x.startswith("PARTIAL ")]
    w2 = [i for i, x in enumerate(lines) if "W2 pairs" in x]
    queries = [i for i, x in enumerate(lines) if x.startswith("PROGRESS ") and " queries: " in x]
    assert part and part[0] < w2[0] and part[-1] < queries[0]
    docs = [json.loads(Path(lines[i].split(" ", 1)[1]).read_text()) for i in part]
    assert docs[0]["stage"] == "sets" and "inter_pairs" not in docs[0] and docs[-1]["final"]
    assert Path(lines[part[0]].split(" ", 1)[1]).parent == pdir
    # lsm eval in a fresh process under the worker's settings: in this process earlier tests have run the
    # encoder under other torch thread counts, and text embeddings (so near-tied scores, so a mean AP) can
    # differ in their last bits with the thread count (seen: a mean AP 5e-9 apart when run in-process)
    args = ["eval", str(samples), "--out", str(tmp_path / "cli"), "--modes", "segmentation",
            "--resolutions", "0.2,0.4", "--quiet", "--no-figures"]
    p = subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, env=_env(),
                       cwd=str(REPO), timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    worker = json.loads((tmp_path / "worker" / "summary.json").read_text())
    cli = json.loads((tmp_path / "cli" / "summary.json").read_text())
    assert _tables(worker) == _tables(cli)  # bit for bit
    assert docs[-1]["intra"] == cli["intra"] and docs[-1]["inter_summary"] == cli["inter_summary"]
    assert docs[-1]["inter_pairs"] == cli["inter_pairs"]


def test_panels_show_the_intra_figure_while_w2_is_pending(samples, tmp_path, monkeypatch):
    """The dashboard's eval service (a real child process): every status it answers while the
    worker runs has the intra figure once the sets are done, with the other panels pending."""
    from app.services.eval_panels import EvalPanels
    from app.services.jobs import EventBus
    from app.services.maps import MapCatalogue

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    cat = MapCatalogue([samples])
    panels = EvalPanels(cat, EventBus(), options=dict(OPTIONS))
    info = next(iter(cat.infos.values()))
    seen = []
    r = panels.status(info, start=True)
    t0 = time.time()
    while r["status"] == "running":
        assert time.time() - t0 < 300
        if r.get("figures"):
            seen.append(r)
        time.sleep(0.01)
        r = panels.status(info, start=False)
    assert r["status"] == "done", r
    assert seen, "no partial figures while the evaluation ran"
    first = seen[0]
    assert first["figures"]["intra"]["data"] and first["figures"]["resolution"] == {
        "pending": "computing the queries at each cell size…"}
    stages = [s["summary"]["partial"] for s in seen]
    assert stages == sorted(stages, key=["sets", "w2"].index)
    for s in seen:
        if s["summary"]["partial"] == "sets":
            assert "pending" in s["figures"]["w2"] and "pending" in s["figures"]["box"]
    fr = [s["progress"] for s in seen] + [1.0]
    assert all(b >= a for a, b in zip(fr, fr[1:]))
    assert r["figures"]["intra"] == first["figures"]["intra"]  # the partial intra figure is the final one


def _rss_file_mb() -> float:
    return int(next(x for x in open("/proc/self/status") if x.startswith("RssFile")).split()[1]) / 1024


def test_release_pages_drops_a_mapped_matrix_from_the_process_and_keeps_its_values(tmp_path):
    """An evaluation drops the pages of a memory-mapped map after each stage (they stay in the page
    cache): the process's resident file pages fall by about the matrix, and reads give the same."""
    from backend.evaluation.run import release_pages
    from backend.io import write_map
    from backend.latent_map import LatentMap, MapMeta

    n, d = 60_000, 256  # 29 MiB of float16 features
    rng = np.random.default_rng(0)
    idx = np.stack(np.unravel_index(np.arange(n), (100, 100, 6)), axis=1).astype(np.int32)
    f = rng.standard_normal((n, d)).astype(np.float16)
    path = write_map(LatentMap(idx, f, 0.05, np.zeros(3), None, None, None, None, MapMeta(method="m", encoder="e")),
                     tmp_path / "big.lsm.h5")
    m = read_map(path, mmap=True)
    assert isinstance(m.features, np.memmap)
    total = float(np.asarray(m.features, np.float32).sum())  # every page touched
    before = _rss_file_mb()
    release_pages(m)
    after = _rss_file_mb()
    assert before - after > 0.8 * n * d * 2 / 2**20, (before, after)
    assert float(np.asarray(m.features, np.float32).sum()) == total
    release_pages(read_map(path))  # an in-memory map: nothing to drop, no error
