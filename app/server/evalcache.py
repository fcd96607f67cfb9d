"""The evaluation behind the distinctness and resolution panels: a cached `lsm eval` result.

Where it comes from, in order:

1. ``--eval DIR``: the ``summary.json`` an `lsm eval` run wrote there;
2. the cache beside the maps, ``<folder of the first map>/_eval/<key>/`` (key: a hash of the map
   files' paths, sizes and modification times), written by an earlier dashboard run;
3. computed in the background on first need (``backend.evaluation.evaluate`` with the paper's
   options, progress reported to the page) and written to that cache like `lsm eval` would
   (tables, ``summary.json``, ``report.html``; atomically, via a staging folder).

The page gets plotly figures made by ``app.figures`` from the tables, for the (method, encoder)
group of the map it shows.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from backend.errors import LSMError

if TYPE_CHECKING:  # pragma: no cover
    from app.state import AppState


# The dashboard's own run: every distinctness number, and queryability / F1 against cell size in
# segmentation mode only (one GEMM per map; the vlmaps mode's post-processing of 40 queries per
# map and cell size takes minutes). For every mode, run `lsm eval` and pass its folder as --eval.
DEFAULT_OPTIONS = {"modes": ("segmentation",)}


def options(state: "AppState") -> dict:
    return {"preset": "paper", **DEFAULT_OPTIONS, **(state.eval_options or {})}


def cache_dir(state: "AppState") -> Path:
    first = Path(next(iter(state.infos.values())).path).resolve().parent
    base = first / "_eval"
    try:
        base.mkdir(parents=True, exist_ok=True)
        probe = base / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError:
        base = Path(tempfile.gettempdir()) / "lsm-inspector-eval"
    import hashlib

    opt = hashlib.sha256(json.dumps(options(state), sort_keys=True, default=str).encode()).hexdigest()[:8]
    return base / f"{state.eval_key()}-{opt}"


def _load(folder: Path) -> dict | None:
    f = folder / "summary.json"
    if not f.is_file():
        return None
    try:
        return json.loads(f.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise LSMError(f"cannot read the eval summary ({e})", path=f) from None


def _compute(state: "AppState", out: Path, progress) -> dict:
    """Run the evaluation in a child process (one thread, lower priority) and read its result."""
    import os
    import subprocess
    import sys

    paths = [i.path for i in state.infos.values() if i.has_labels]
    if not paths:
        raise LSMError("no loaded map has ground-truth labels; distinctness needs them")
    opts = options(state)
    cmd = [sys.executable, "-m", "app.server.evalworker", "--out", str(out), "--options", json.dumps(opts, default=list)]
    if state.encoder_id:
        cmd += ["--encoder", state.encoder_id]
    if state.force_encoder:
        cmd.append("--force-encoder")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}
    repo = Path(__file__).resolve().parents[2]
    env["PYTHONPATH"] = str(repo) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    errlog = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(cmd + paths, stdout=subprocess.PIPE, stderr=errlog, text=True, env=env, cwd=str(repo))
    with state.lock:
        state.eval_process = proc
    error = None
    try:
        for line in proc.stdout:
            line = line.rstrip("\n")
            if line.startswith("PROGRESS "):
                _, frac, *msg = line.split(" ", 2)
                try:
                    progress(float(frac), msg[0] if msg else "")
                except ValueError:
                    pass
            elif line.startswith("ERROR "):
                error = line[6:]
        rc = proc.wait()
    finally:
        with state.lock:
            state.eval_process = None
    if state.closing:
        raise LSMError("evaluation stopped (the server is shutting down)")
    errlog.seek(0)
    tail = errlog.read().strip().splitlines()[-1:]
    errlog.close()
    if rc != 0 or error:
        raise LSMError(error or f"the evaluation process failed (exit code {rc}){': ' + tail[0] if tail else ''}")
    tables = _load(out)
    if tables is None:
        raise LSMError("the evaluation finished but wrote no summary.json", path=out)
    return tables


def _ensure(state: "AppState", *, start: bool) -> None:
    """Load the result if it exists, else start computing it (once)."""
    from app.state import Job

    with state.lock:
        if state.eval_result is not None or (state.eval_job is not None and state.eval_job.status == "running"):
            return
        failed = state.eval_job is not None and state.eval_job.status == "error"
    if state.eval_dir is not None:
        tables = _load(state.eval_dir)
        if tables is None:
            raise LSMError("no summary.json in the --eval folder; run `lsm eval MAPS --out DIR` first",
                           path=state.eval_dir, field="--eval")
        with state.lock:
            state.eval_result = {"tables": tables, "source": f"--eval {state.eval_dir}", "out_dir": str(state.eval_dir)}
        return
    out = cache_dir(state)
    tables = _load(out)
    if tables is not None:
        with state.lock:
            state.eval_result = {"tables": tables, "source": "cache", "out_dir": str(out)}
        return
    if not start or failed:
        return

    def run(progress):
        tables = _compute(state, out, progress)
        with state.lock:
            state.eval_result = {"tables": tables, "source": "computed in the background", "out_dir": str(out)}
        return True

    with state.lock:
        if state.eval_job is None or state.eval_job.status != "running":
            state.eval_job = Job("eval", run, state.events)


def _jsonable(fig) -> dict:
    return json.loads(fig.to_json())


def _empty(fig) -> bool:
    def n(t):
        for a in ("x", "y"):
            v = getattr(t, a, None)
            if v is not None and len(v):
                return len(v)
        return 0
    return not any(n(t) for t in fig.data)


def figures(state: "AppState", tables: dict) -> dict[str, Any]:
    """Plotly JSON of the four bottom panels, for the (method, encoder) group of the main map."""
    import numpy as np

    from app import figures as F

    info = state.infos[state.main_id]
    group = (info.method, state.encoder_id or info.encoder)
    key = (id(tables), group)
    cached = getattr(state, "_eval_figs", None)
    if cached is not None and cached[0] == key:
        return cached[1]
    sim = bool(tables.get("simulated"))
    out: dict[str, Any] = {}
    intra = tables.get("intra") or []
    fig = F.intra_ratio_histogram(intra, simulated=False)
    out["intra"] = {"empty": "no labels with enough voxels"} if _empty(fig) else _jsonable(fig)
    pairs = tables.get("inter_pairs") or {}
    if pairs and len(pairs.get("w2", [])):
        cols = {k: np.asarray(v) for k, v in pairs.items()}
        sel = (cols["method"] == group[0]) & (cols["encoder"] == group[1])
        if sel.any():
            g = {k: v[sel] for k, v in cols.items()}
            w2 = _jsonable(F.w2_histograms(g, simulated=False))
            w2["layout"].pop("annotations", None)  # subplot title: the panel header names the group
            out["w2"] = w2
            out["box"] = _jsonable(F.label_boxplots(g, tables.get("inter_summary") or [], method=group[0],
                                                    encoder=group[1], simulated=False))
    msg = (f"no inter-map pairs for {group[0]} ({group[1]}): W2 needs two or more maps of the same method "
           f"and encoder")
    out.setdefault("w2", {"empty": msg})
    out.setdefault("box", {"empty": msg})
    res = tables.get("resolution") or []
    sizes = {r.get("cell_size") for r in res}
    if len(sizes) >= 2:
        out["resolution"] = _jsonable(F.f1_vs_cell_size(res, simulated=False))
    else:
        out["resolution"] = {"empty": "the map set has a single cell size"}
    for v in out.values():
        if "layout" in v:
            v["layout"].pop("title", None)
            v["layout"].pop("width", None)
            v["layout"].pop("height", None)
            v["layout"].pop("template", None)
    out["_simulated"] = sim
    state._eval_figs = (key, out)
    return out


def status(state: "AppState", *, start: bool = True) -> dict:
    """The page's view of the evaluation: progress while running, figures when done."""
    _ensure(state, start=start)
    with state.lock:
        job = state.eval_job
        res = state.eval_result
    if res is not None:
        figs = figures(state, res["tables"])
        summ = {"simulated": res["tables"].get("simulated"), "n_maps": len(res["tables"].get("maps") or []),
                "modes": (res["tables"].get("options") or {}).get("modes"),
                "inter_summary": [r for r in res["tables"].get("inter_summary") or [] if r.get("kind") == "method"],
                "timings": res["tables"].get("timings")}
        return {"name": "eval", "status": "done", "progress": 1.0, "message": "", "error": None,
                "elapsed_s": job.as_dict()["elapsed_s"] if job else 0.0, "source": res["source"],
                "out_dir": res["out_dir"], "figures": {k: v for k, v in figs.items() if not k.startswith("_")},
                "summary": summ}
    if job is not None:
        d = job.as_dict()
        d["source"] = "computing"
        return d
    return {"name": "eval", "status": "idle", "progress": 0.0, "error": None, "elapsed_s": 0.0,
            "message": "not computed yet (GET /api/eval starts it)"}
