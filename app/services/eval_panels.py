"""The evaluation behind the distinctness and resolution panels: a cached `lsm eval` result, shared.

Where it comes from, in order:

1. ``--eval DIR``: the ``summary.json`` an `lsm eval` run wrote there;
2. the user's cache, ``$XDG_CACHE_HOME/lsm-inspector/eval/<key>/`` (default ``~/.cache``; key: a
   hash of the map files' paths, sizes and modification times, and of the options), written by an
   earlier run; its folders are made 0700 and refused if a link, another user's or writable by
   others (``backend.io.atomic.private_dir``), so no other user can plant or read a result;
3. read only: ``<folder of the first map>/_eval/<key>/``, where earlier versions wrote it, if this
   user owns it and nobody else can write it;
4. computed in the background on first need (a POST; a read never writes), in a child process
   (``python -m app.services.evalworker``: two compute threads at nice 10, so the dashboard
   stays responsive) and written to the user's cache like `lsm eval` would (atomically, via a
   staging folder). While it runs, the page gets the panels that are ready: the worker writes the
   partial distinctness tables (the intra rows once every map's label sets are done, then the W2
   pairs as blocks finish) to a private temporary folder and says so on a ``PARTIAL`` line; the
   status of a running job carries their figures, the panels still computing as ``pending``.

The page gets plotly figures made by ``app.figures`` from the tables, for the (method, encoder)
group of the map it shows. One result for every session; its progress is a global ``job`` event.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np

from backend.errors import LSMError
from backend.io.atomic import private_dir, user_cache_dir

from app import figures as F

from .jobs import EventBus, Job
from .maps import MapCatalogue, MapInfo

# The dashboard's own run: every distinctness number, and queryability / F1 against cell size in
# segmentation mode only (one GEMM per map; the vlmaps mode's post-processing of 40 queries per
# map and cell size takes minutes). For every mode, run `lsm eval` and pass its folder as --eval.
DEFAULT_OPTIONS = {"modes": ("segmentation",)}
REPO = Path(__file__).resolve().parents[2]


def _load(folder: Path) -> dict | None:
    f = folder / "summary.json"
    if not f.is_file():
        return None
    try:
        return json.loads(f.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise LSMError(f"cannot read the eval summary ({e})", path=f) from None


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


PENDING = {"intra": "computing the label sets…", "w2": "computing the W2 pairs…", "box": "computing the W2 pairs…",
           "resolution": "computing the queries at each cell size…"}


def figures(tables: dict, group: tuple[str, str], *, pending: tuple[str, ...] = ()) -> dict[str, Any]:
    """Plotly JSON of the four bottom panels for one (method, encoder) group; the panels in
    ``pending`` (still being computed: a partial result) are ``{"pending": message}``."""
    out: dict[str, Any] = {k: {"pending": PENDING[k]} for k in pending}
    if "intra" not in out:
        fig = F.intra_ratio_histogram(tables.get("intra") or [], simulated=False)
        out["intra"] = {"empty": "no labels with enough voxels"} if _empty(fig) else _jsonable(fig)
    pairs = tables.get("inter_pairs") or {} if "w2" not in out else {}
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
    if "resolution" in out:
        pass
    elif len({r.get("cell_size") for r in res}) >= 2:
        out["resolution"] = _jsonable(F.f1_vs_cell_size(res, simulated=False))
    else:
        out["resolution"] = {"empty": "the map set has a single cell size"}
    for v in out.values():
        if "layout" in v:
            for k in ("title", "width", "height", "template"):
                v["layout"].pop(k, None)
    return out


class EvalPanels:
    """The shared eval result: found, or computed once in a child process, and its figures per group."""

    def __init__(self, catalogue: MapCatalogue, bus: EventBus, *, eval_dir: str | Path | None = None,
                 options: dict | None = None) -> None:
        self.catalogue = catalogue
        self.bus = bus
        self.eval_dir = Path(eval_dir) if eval_dir else None
        self.options = {"preset": "paper", **DEFAULT_OPTIONS, **(options or {})}
        self.lock = threading.Lock()
        self.job: Job | None = None
        self.result: dict | None = None
        self.process: subprocess.Popen | None = None
        self.closing = False
        self.partial: dict | None = None  # the distinctness tables ready so far while computing (stage, tables)
        self._figs: dict[tuple, dict] = {}

    # ------------------------------------------------------------------ where
    def key(self) -> str:
        """Hash of the map files (resolved path, size, modification time) and of the options."""
        h = hashlib.sha256()
        for p in sorted(Path(i.path) for i in self.catalogue.infos.values()):
            st = p.stat()
            h.update(f"{p.resolve()}|{st.st_size}|{int(st.st_mtime)}\n".encode())
        opt = hashlib.sha256(json.dumps(self.options, sort_keys=True, default=str).encode()).hexdigest()[:8]
        return f"{h.hexdigest()[:16]}-{opt}"

    def cache_dir(self, *, create: bool = False) -> Path | None:
        """``<user cache>/eval/<key>``; its parent folders are made 0700 with ``create`` (else None
        when they are missing). LSMError if they are a link, another user's or writable by others."""
        root = private_dir(user_cache_dir("eval"), below=user_cache_dir().parent, create=create, field="eval cache")
        return None if root is None else root / self.key()

    def legacy_dir(self) -> Path | None:
        """``<folder of the first map>/_eval/<key>`` (earlier versions' cache, read only) when it holds
        a result and is this user's, not writable by others; else None."""
        maps = Path(next(iter(self.catalogue.infos.values())).path).resolve().parent
        try:
            return private_dir(maps / "_eval" / self.key(), below=maps)
        except LSMError:
            return None

    # ------------------------------------------------------------------ compute
    def _compute(self, out: Path, progress) -> dict:
        """Run the evaluation in a child process (one thread, lower priority) and read its result."""
        paths = [str(i.path) for i in self.catalogue.infos.values() if i.header.has_labels]
        if not paths:
            raise LSMError("no loaded map has ground-truth labels; distinctness needs them")
        cmd = [sys.executable, "-m", "app.services.evalworker", "--out", str(out),
               "--options", json.dumps(self.options, default=list)]
        if self.catalogue.encoder_id:
            cmd += ["--encoder", self.catalogue.encoder_id]
        if self.catalogue.force_encoder:
            cmd.append("--force-encoder")
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
               "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}
        env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        errlog = tempfile.TemporaryFile(mode="w+")
        pdir = Path(tempfile.mkdtemp(prefix="lsm-eval-partial-"))  # 0700: the partial tables of this run
        cmd += ["--partial", str(pdir)]
        proc = subprocess.Popen(cmd + paths, stdout=subprocess.PIPE, stderr=errlog, text=True, env=env, cwd=str(REPO))
        with self.lock:
            self.process = proc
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
                elif line.startswith("PARTIAL "):
                    self._take_partial(Path(line[8:]), pdir)
                elif line.startswith("ERROR "):
                    error = line[6:]
            rc = proc.wait()
        finally:
            with self.lock:
                self.process = None
            shutil.rmtree(pdir, ignore_errors=True)
        if self.closing:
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

    def _take_partial(self, f: Path, pdir: Path) -> None:
        """Read one partial table file of the worker (in our own ``pdir`` only) and keep it for the page."""
        if f.parent != pdir:
            return
        try:
            tables = json.loads(f.read_text(encoding="utf-8"))
            f.unlink()
        except (OSError, ValueError):
            return
        with self.lock:
            tables["seq"] = (self.partial or {}).get("seq", 0) + 1
            self.partial = tables

    def _ensure(self, *, start: bool) -> None:
        """Load the result if it exists, else start computing it (once)."""
        with self.lock:
            if self.result is not None or (self.job is not None and self.job.status == "running"):
                return
            failed = self.job is not None and self.job.status == "error"
        if self.eval_dir is not None:
            tables = _load(self.eval_dir)
            if tables is None:
                raise LSMError("no summary.json in the --eval folder; run `lsm eval MAPS --out DIR` first",
                               path=self.eval_dir, field="--eval")
            with self.lock:
                self.result = {"tables": tables, "source": f"--eval {self.eval_dir}", "out_dir": str(self.eval_dir)}
            return
        for out in (self.cache_dir(), self.legacy_dir()):
            tables = _load(out) if out is not None else None
            if tables is not None:
                with self.lock:
                    self.result = {"tables": tables, "source": "cache", "out_dir": str(out)}
                return
        if not start or failed:
            return

        def run(progress):
            with self.lock:
                self.partial = None
            out = self.cache_dir(create=True)
            tables = self._compute(out, progress)
            with self.lock:
                self.result = {"tables": tables, "source": "computed in the background", "out_dir": str(out)}
            return True

        with self.lock:
            if self.job is None or self.job.status != "running":
                self.job = Job("eval", run, self.bus)

    # ------------------------------------------------------------------ the page's view
    def status(self, info: MapInfo, *, start: bool = True) -> dict:
        """Progress while running, the figures for ``info``'s (method, encoder) group when done."""
        self._ensure(start=start)
        with self.lock:
            job, res = self.job, self.result
        if res is not None:
            tables = res["tables"]
            group = (info.header.method, self.catalogue.encoder_id or info.header.encoder)
            key = (id(tables), group)
            with self.lock:
                figs = self._figs.get(key)
            if figs is None:
                figs = figures(tables, group)
                with self.lock:
                    self._figs[key] = figs
            summ = {"simulated": tables.get("simulated"), "n_maps": len(tables.get("maps") or []),
                    "modes": (tables.get("options") or {}).get("modes"),
                    "inter_summary": [r for r in tables.get("inter_summary") or [] if r.get("kind") == "method"],
                    "timings": tables.get("timings")}
            return {"name": "eval", "status": "done", "progress": 1.0, "message": "", "error": None,
                    "elapsed_s": job.as_dict()["elapsed_s"] if job else 0.0, "source": res["source"],
                    "out_dir": res["out_dir"], "figures": figs, "summary": summ}
        if job is not None:
            out = {**job.as_dict(), "source": "computing"}
            with self.lock:
                part = self.partial if job.status == "running" else None
            if part is not None:
                group = (info.header.method, self.catalogue.encoder_id or info.header.encoder)
                pending = ("resolution",) if part.get("final") else (
                    ("w2", "box", "resolution") if part.get("stage") == "sets" else ("resolution",))
                key = ("partial", part["seq"], group)
                with self.lock:
                    figs = self._figs.get(key)
                if figs is None:
                    figs = figures(part, group, pending=pending)
                    with self.lock:  # the figures of older partial tables go
                        self._figs = {k: v for k, v in self._figs.items() if k[0] != "partial" or k[1] == key[1]}
                        self._figs[key] = figs
                out.update(figures=figs, summary={"partial": part.get("stage"), "partial_seq": part["seq"],
                                                  "final_w2": bool(part.get("final"))})
            return out
        return {"name": "eval", "status": "idle", "progress": 0.0, "error": None, "elapsed_s": 0.0,
                "message": "not computed yet (POST /api/eval starts it)"}

    def close(self) -> None:
        """Stop a running child process (our own: the background eval run)."""
        self.closing = True
        with self.lock:
            proc = self.process
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
