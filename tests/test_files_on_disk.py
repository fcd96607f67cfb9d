"""Files on disk (issue 12 §3 output paths, §5, the SIGKILL part of §6): every writer refuses a bad
output path with one line, results follow the umask, a killed writer leaves nothing under a target
name and the next run of the same command removes its temporary files, exports never replace a file
unless told to, and temporary files are never taken for results."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from app.cli import main
from backend import LatentMap, LSMError, MapMeta
from backend.io import find_maps, read_map, write_map
from backend.io.atomic import atomic_path, remove_stale_temps, write_bytes_atomic
from backend.io.export import export_points

REPO = Path(__file__).resolve().parents[1]
ROOT = os.geteuid() == 0
TEMP = re.compile(r"\..+\.\d+\.[a-z0-9_]{8}\.tmp(\.[A-Za-z0-9]+)?")  # .{name}.{pid}.{random}.tmp[suffix]


def tiny_map(n: int = 50, d: int = 8, seed: int = 0) -> LatentMap:
    rng = np.random.default_rng(seed)
    idx = np.stack(np.unravel_index(rng.choice(10 * 10 * 4, n, replace=False), (10, 10, 4)), 1)
    return LatentMap(idx, rng.normal(size=(n, d)).astype(np.float16), 0.05,
                     meta=MapMeta(method="t", encoder="minilm", scene="s"))


def temps(folder: Path) -> list[str]:
    return sorted(p.name for p in Path(folder).iterdir() if TEMP.fullmatch(p.name))


def dead_pid() -> int:
    """The pid of a process that has just exited (not reused within the test, in practice)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def one_line(capsys, *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err
    return err


# ------------------------------------------------------------------------------ bad output paths
def _unwritable(tmp_path: Path) -> Path:
    """A folder this process cannot create files in: chmod 0500, or (as root, where chmod does not
    stop writes) /sys, whose sysfs refuses new files even to root."""
    if not ROOT:
        d = tmp_path / "ro"
        d.mkdir()
        d.chmod(0o500)
        return d
    probe = Path("/sys") / f".lsm-probe-{os.getpid()}"
    try:
        probe.write_bytes(b"")
    except OSError:
        return Path("/sys")
    probe.unlink()
    pytest.skip("running as root and /sys accepts new files: no unwritable folder to test with")


CASES = ["directory", "parent_is_file", "ancestor_is_file", "unwritable", "parent_cannot_be_made"]


def bad_path(tmp_path: Path, case: str, name: str) -> tuple[Path, str]:
    """An output path of kind ``case`` (file name ``name``) and a word the message must contain."""
    (tmp_path / "afile").write_bytes(b"x")
    if case == "directory":
        (tmp_path / name).mkdir()
        return tmp_path / name, "is a directory"
    if case == "parent_is_file":
        return tmp_path / "afile" / name, "afile is a file"
    if case == "ancestor_is_file":
        return tmp_path / "afile" / "sub" / name, "afile is a file"
    ro = _unwritable(tmp_path)
    if case == "unwritable":
        return ro / name, "cannot"
    return ro / "new" / name, "cannot make its folder"


@pytest.mark.parametrize("case", CASES)
def test_library_writers_refuse_bad_paths_with_one_line(tmp_path, case):
    m = tiny_map()
    writers = {
        "x.lsm.h5": lambda p: write_map(m, p),
        "x.ply": lambda p: export_points(p, m.positions, np.zeros((m.n, 3), np.uint8)),
        "x.csv": lambda p: write_bytes_atomic(p, b"a,b\n"),
    }
    for name, write in writers.items():
        sub = tmp_path / name.replace(".", "_")
        sub.mkdir()
        path, needle = bad_path(sub, case, name)
        with pytest.raises(LSMError) as e:
            write(path)
        msg = str(e.value)
        assert len(msg.splitlines()) == 1 and needle in msg and str(path) in msg, msg
        assert temps(sub) == []


@pytest.mark.parametrize("case", [c for c in CASES if c != "directory"])
def test_report_writer_refuses_bad_folders(tmp_path, case):
    """app.report.write_report / render_images make their folder: a file in the way is one line."""
    from app.report import find_browser, render_images, write_report

    path, needle = bad_path(tmp_path, case, "report")
    writers = [lambda: write_report({}, path, simulated=True, images=False)]
    if find_browser() is not None:  # without one, render_images says so first
        writers.append(lambda: render_images({}, path))
    for write in writers:
        with pytest.raises(LSMError) as e:
            write()
        assert needle in str(e.value) and len(str(e.value).splitlines()) == 1
    (tmp_path / "report_file").write_bytes(b"x")
    with pytest.raises(LSMError, match="expected a folder"):
        write_report({}, tmp_path / "report_file", simulated=True, images=False)


@pytest.mark.parametrize("case", CASES)
def test_cli_writers_refuse_bad_paths_exit_2(tmp_path, case, capsys):
    """`lsm query --out`, `lsm import -o`, `lsm samples --out`, `lsm eval --out`: exit 2, one line."""
    src = tmp_path / "src"
    src.mkdir()
    mp = write_map(tiny_map(d=384), src / "m.lsm.h5")
    from tests import _files as F

    vl = F.write_h5(src / "scene7" / "vlmap" / "vlmaps.h5df", F.vlmaps_arrays())
    commands = {
        "q.npy": lambda o: ["query", str(mp), "sofa", "--out", o],
        "q.ply": lambda o: ["query", str(mp), "sofa", "--out", o],
        "i.lsm.h5": lambda o: ["import", "vlmaps", str(vl), "-o", o],
    }
    if case != "directory":  # a folder is what these two expect
        commands["samples"] = lambda o: ["samples", "--houses", "1", "--cell-size", "0.5", "--out", o, "--quiet"]
        commands["results"] = lambda o: ["eval", str(mp), "--out", o, "--no-figures", "--quiet"]
    else:
        (tmp_path / "samples_file").write_bytes(b"x")
        for argv in (["samples", "--out", str(tmp_path / "samples_file"), "--quiet"],
                     ["eval", str(mp), "--out", str(tmp_path / "samples_file"), "--no-figures", "--quiet"]):
            assert main(argv) == 2
            one_line(capsys, "expected a folder")
    for name, argv in commands.items():
        sub = tmp_path / name.replace(".", "_")
        sub.mkdir()
        path, needle = bad_path(sub, case, name)
        assert main(argv(str(path))) == 2, name
        one_line(capsys, needle, str(path))
        assert temps(sub) == [] and (case == "directory" or not path.exists())


def test_export_save_refuses_bad_folder(tmp_path):
    """The dashboard's export folder (app.services.exports.save): a 4xx LSMError, never an OSError."""
    from app.services import exports

    (tmp_path / "afile").write_bytes(b"x")
    for folder, needle in ((tmp_path / "afile", "afile is a file"), (_unwritable(tmp_path), "")):
        with pytest.raises(LSMError) as e:
            exports.save(folder, "view", "csv", b"a\n")
        assert 400 <= e.value.status < 500 and needle in str(e.value)
    (tmp_path / "exp" / "view.csv").mkdir(parents=True)  # the target name is taken by a folder
    with pytest.raises(LSMError, match="is a directory") as e:
        exports.save(tmp_path / "exp", "view", "csv", b"a\n")
    assert 400 <= e.value.status < 500


# ------------------------------------------------------------------------------ far-away coordinates
@pytest.mark.parametrize("attr,value", [("origin", (1e20, 0.0, 0.0)), ("cell_size", 1e20)])
def test_coordinates_of_1e20_are_refused(tmp_path, attr, value, capsys):
    p = write_map(tiny_map(d=384), tmp_path / "far.lsm.h5")
    with h5py.File(p, "a") as h:
        h.attrs[attr] = np.asarray(value, dtype=np.float64)
    with pytest.raises(LSMError, match="1e9 m") as e:
        read_map(p)
    assert len(str(e.value).splitlines()) == 1
    assert main(["query", str(p), "sofa"]) == 2
    one_line(capsys, "far.lsm.h5", "1e9 m")


@pytest.mark.parametrize("attr,value", [("origin", (1e20, 0.0, 0.0)), ("cell_size", 1e20)])
def test_info_refuses_coordinates_of_1e20(tmp_path, attr, value, capsys):
    """The header read checks the frame (origin, cell size) from metadata alone."""
    p = write_map(tiny_map(d=384), tmp_path / "far.lsm.h5")
    with h5py.File(p, "a") as h:
        h.attrs[attr] = np.asarray(value, dtype=np.float64)
    assert main(["info", str(p)]) == 2
    one_line(capsys, "far.lsm.h5", "1e9 m")


# ------------------------------------------------------------------------------ modes follow the umask
MODE_SCRIPT = r"""
import os, sys
os.umask(int(sys.argv[1], 8))
out = sys.argv[2]
sys.path.insert(0, os.path.join(sys.argv[3], "tests"))
import numpy as np
from app.cli import main
from app.services import exports
from backend import LatentMap, MapMeta
from backend.evaluation import staged_output
from backend.io import write_map
from backend.io.atomic import write_text_atomic
rng = np.random.default_rng(0)
idx = np.stack(np.unravel_index(rng.choice(400, 50, replace=False), (10, 10, 4)), 1)
m = LatentMap(idx, rng.normal(size=(50, 384)).astype(np.float16), 0.05, meta=MapMeta(method="t", encoder="minilm"))
write_map(m, os.path.join(out, "m.lsm.h5"))
assert main(["query", os.path.join(out, "m.lsm.h5"), "sofa", "--out", os.path.join(out, "q.npy")]) == 0
assert main(["query", os.path.join(out, "m.lsm.h5"), "sofa", "--out", os.path.join(out, "q.ply")]) == 0
exports.save(out, "export", "csv", b"a\n", overwrite=False)
with staged_output(os.path.join(out, "results")) as tmp:
    write_text_atomic(os.path.join(tmp, "summary.json"), "{}")
    os.mkdir(os.path.join(tmp, "figures"))
    write_text_atomic(os.path.join(tmp, "figures", "a.svg"), "<svg/>")
"""


@pytest.mark.parametrize("umask,file_mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_modes_follow_the_umask(tmp_path, umask, file_mode):
    env = {**os.environ, "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1"}
    r = subprocess.run([sys.executable, "-c", MODE_SCRIPT, oct(umask), str(tmp_path), str(REPO)], env=env,
                       capture_output=True, text=True, timeout=300, cwd=str(REPO))
    assert r.returncode == 0, r.stderr[-2000:]
    files = ["m.lsm.h5", "q.npy", "q.ply", "export.csv", "results/summary.json", "results/figures/a.svg"]
    modes = {f: oct((tmp_path / f).stat().st_mode & 0o777) for f in files}
    assert modes == {f: oct(file_mode) for f in files}
    assert oct((tmp_path / "results").stat().st_mode & 0o777) == oct(0o777 & ~umask)
    assert temps(tmp_path) == [] and temps(tmp_path / "results") == []


# ------------------------------------------------------------------------------ no clobber
def test_export_save_without_overwrite_is_atomic(tmp_path):
    from app.services import exports

    exports.save(tmp_path, "v", "csv", b"first\n", overwrite=False)
    with pytest.raises(LSMError, match="already exists") as e:
        exports.save(tmp_path, "v", "csv", b"second\n", overwrite=False)
    assert e.value.status == 409 and (tmp_path / "v.csv").read_bytes() == b"first\n"
    exports.save(tmp_path, "v", "csv", b"third\n", overwrite=True)
    assert (tmp_path / "v.csv").read_bytes() == b"third\n" and temps(tmp_path) == []

    # the race a check-then-write loses: the file appears after the writer started
    target = tmp_path / "race.csv"
    with pytest.raises(LSMError, match="already exists"):
        with atomic_path(target, no_clobber=True) as tmp:
            tmp.write_bytes(b"late writer\n")
            target.write_bytes(b"early writer\n")  # another writer wins meanwhile
    assert target.read_bytes() == b"early writer\n" and temps(tmp_path) == []

    # many threads, one name: exactly one wins, nobody's bytes are replaced
    results = []

    def save(k):
        try:
            exports.save(tmp_path, "many", "json", f"{k}\n".encode(), overwrite=False)
            results.append(k)
        except LSMError as err:
            assert err.status == 409
    threads = [threading.Thread(target=save, args=(k,)) for k in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 1 and (tmp_path / "many.json").read_bytes() == f"{results[0]}\n".encode()


def test_no_hardlink_publish_is_an_atomic_noreplace_rename(tmp_path):
    """The path for file systems without hard links: renameat2(RENAME_NOREPLACE) publishes the
    temporary file whole or refuses an existing target (never an empty placeholder under the name)."""
    from backend.io.atomic import _rename_noreplace

    tmp, target = tmp_path / ".t.tmp", tmp_path / "t.csv"
    tmp.write_bytes(b"whole\n")
    if not _rename_noreplace(tmp, target, field=None):
        pytest.skip("renameat2(RENAME_NOREPLACE) is not supported here")
    assert target.read_bytes() == b"whole\n" and not tmp.exists()
    tmp.write_bytes(b"late\n")
    with pytest.raises(LSMError, match="already exists") as e:
        _rename_noreplace(tmp, target, field="--out")
    assert e.value.status == 409 and target.read_bytes() == b"whole\n"


# ------------------------------------------------------------------------------ stale temporaries
def test_stale_temps_of_the_same_target_are_removed(tmp_path):
    gone, live = dead_pid(), os.getppid()
    stale = [tmp_path / f".m.lsm.h5.{gone}.abcdefgh.tmp", tmp_path / f".q.ply.{gone}.abcdefgh.tmp.ply"]
    kept = [tmp_path / f".m.lsm.h5.{live}.abcdefgh.tmp",        # a live writer's
            tmp_path / f".m.lsm.h5.{os.getpid()}.abcdefgh.tmp",  # this process's (another thread's)
            tmp_path / f".other.lsm.h5.{gone}.abcdefgh.tmp",     # another target's
            tmp_path / f".m.lsm.h5.x.{gone}.abcdefgh.tmp",       # not the same target (m.lsm.h5.x)
            tmp_path / "m.lsm.h5.tmp"]                           # not a temporary name at all
    for p in stale + kept:
        p.write_bytes(b"partial")
    staging = tmp_path / f".results.{gone}.abcdefgh.tmp"
    (staging / "figures").mkdir(parents=True)
    (staging / "figures" / "a.png").write_bytes(b"partial")
    write_map(tiny_map(), tmp_path / "m.lsm.h5")
    write_bytes_atomic(tmp_path / "q.ply", b"ply")
    from backend.evaluation import staged_output

    with staged_output(tmp_path / "results") as tmp:
        (tmp / "summary.json").write_text("{}")
    assert not any(p.exists() for p in stale) and not staging.exists()
    assert all(p.exists() for p in kept)
    assert remove_stale_temps(tmp_path / "m.lsm.h5") == []


def test_temp_files_are_never_listed_as_maps(tmp_path):
    from app.services.maps import MapCatalogue

    real = write_map(tiny_map(d=384), tmp_path / "m.lsm.h5")
    (tmp_path / f".x.lsm.h5.{dead_pid()}.abcdefgh.tmp").write_bytes(real.read_bytes())  # a killed writer's
    (tmp_path / ".x.lsm.h5.123.abcdefgh.tmp").write_bytes(real.read_bytes())
    assert find_maps([tmp_path]) == [real]
    assert [Path(i.path).name for i in MapCatalogue([tmp_path]).infos.values()] == ["m.lsm.h5"]


# ------------------------------------------------------------------------------ SIGKILL mid-write
def lsm(*args: str) -> list[str]:
    return [sys.executable, "-m", "app.cli", *args]


ENV = {**os.environ, "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}


def kill_when_temp_appears(cmd: list[str], folder: Path, *, timeout: float = 240) -> str:
    """Run ``cmd``; SIGKILL it as soon as a temporary name appears in ``folder``; return that name."""
    folder.mkdir(parents=True, exist_ok=True)
    p = subprocess.Popen(cmd, env=ENV, cwd=str(REPO), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    try:
        while p.poll() is None:
            hit = [n for n in os.listdir(folder) if TEMP.fullmatch(n) and f".{p.pid}." in n]
            if hit:
                os.kill(p.pid, signal.SIGKILL)
                p.wait()
                return hit[0]
            assert time.time() - t0 < timeout, "no temporary file appeared"
            time.sleep(0.0005)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    pytest.fail(f"the command ended before a temporary file was seen: {p.stderr.read().decode()[-500:]}")


def sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def killed_samples(tmp_path_factory):
    """`lsm samples --houses 1` killed while writing a map, then run again: (folder, files after the kill,
    temporary names after the kill)."""
    out = tmp_path_factory.mktemp("samples") / "maps"
    argv = lsm("samples", "--houses", "1", "--cell-size", "0.05", "--out", str(out), "--quiet")
    tmp_name = kill_when_temp_appears(argv, out)
    after_kill = {p.name: sha(p) for p in out.iterdir() if not TEMP.fullmatch(p.name)}
    left = temps(out)
    r = subprocess.run(argv, env=ENV, cwd=str(REPO), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return out, after_kill, left, tmp_name


def test_sigkill_samples_leaves_no_partial_file(killed_samples):
    out, after_kill, left, tmp_name = killed_samples
    assert tmp_name in left  # the kill left its temporary file (what the next run must clean up)
    # every file under a target name was complete: byte-identical to the finished run's (same arguments)
    for name, digest in after_kill.items():
        assert sha(out / name) == digest, f"{name} was partial after the kill"
    assert temps(out) == []  # the next run removed the killed run's temporary files
    manifest = json.loads((out / "manifest.json").read_text())
    files = sorted(r["file"] for r in manifest["maps"])
    assert sorted(p.name for p in out.iterdir()) == sorted([*files, "manifest.json"]) and len(files) >= 2
    for r in manifest["maps"]:
        assert read_map(out / r["file"]).n == r["n_voxels"]


def test_sigkill_query_ply_export(killed_samples, tmp_path):
    out = killed_samples[0]
    mp = str(find_maps([out])[0])
    target = tmp_path / "exports" / "sofa.ply"
    kill_when_temp_appears(lsm("query", mp, "sofa", "--out", str(target)), target.parent)
    assert not target.exists() and len(temps(target.parent)) == 1
    r = subprocess.run(lsm("query", mp, "sofa", "--out", str(target)), env=ENV, cwd=str(REPO),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert temps(target.parent) == [] and target.stat().st_size > 1000
    from backend.io.export import read_points

    assert len(read_points(target)[0]) == read_map(mp).n


def test_sigkill_eval_leaves_no_results(killed_samples, tmp_path):
    out = killed_samples[0]
    mp = str(find_maps([out])[0])
    res = tmp_path / "results"
    argv = lsm("eval", mp, "--out", str(res), "--modes", "segmentation", "--resolutions", "0.2", "--no-figures",
               "--quiet")
    staging = kill_when_temp_appears(argv, tmp_path)
    assert staging.startswith(".results.") and not res.exists()
    r = subprocess.run(argv, env=ENV, cwd=str(REPO), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert temps(tmp_path) == []  # the killed run's staging folder is gone
    from backend.evaluation import FILES

    assert sorted(p.name for p in res.iterdir()) == sorted([*FILES.values(), "summary.json", "report.html"])
    assert json.loads((res / "summary.json").read_text())["maps"]


def test_server_export_into_a_bad_folder_is_a_4xx_json(tmp_path):
    """POST /api/export when the export folder cannot be made: one 4xx JSON line, no absolute path."""
    import httpx

    from tests._server import make_room_set, running_dashboard, session_headers

    maps = make_room_set(tmp_path / "maps")
    (tmp_path / "afile").write_bytes(b"x")
    with running_dashboard([maps[0].parent], export_dir=tmp_path / "afile" / "exports") as d:
        with httpx.Client(base_url=d.url, timeout=120, headers=session_headers()) as c:
            for kind in ("csv", "json", "ply"):
                r = c.post("/api/export", json={"kind": kind, "name": "run1"})
                assert 400 <= r.status_code < 500, (r.status_code, r.text)
                body = r.json()
                assert body["field"] == "name" and "afile is a file" in body["error"], body
                assert str(tmp_path) not in r.text and len(body["error"].splitlines()) == 1


# ------------------------------------------------------------------------------ the dashboard's eval cache
@pytest.fixture
def panels(tmp_path, monkeypatch):
    """EvalPanels on two room maps, the user cache under tmp_path (XDG_CACHE_HOME)."""
    from app.services.eval_panels import EvalPanels
    from app.services.jobs import EventBus
    from app.services.maps import MapCatalogue
    from tests._server import LIGHT_EVAL, make_room_set

    from backend import products

    monkeypatch.setenv("LSM_CACHE_DIR", str(products._native_cache_dir()))  # the compiled kernels stay put
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    maps = make_room_set(tmp_path / "maps")
    cat = MapCatalogue([tmp_path / "maps"])

    def make():
        return EvalPanels(cat, EventBus(), options=LIGHT_EVAL)
    return make, cat, maps


def test_eval_cache_read_writes_nothing(panels, tmp_path):
    make, cat, maps = panels
    r = make().status(cat.infos["room01_sim-a"], start=False)
    assert r["status"] == "idle" and "POST" in r["message"]
    assert not (tmp_path / "cache").exists() and sorted(p.name for p in (tmp_path / "maps").iterdir()) == \
        sorted(p.name for p in maps)


def test_eval_cache_refuses_folders_others_can_write(panels, tmp_path):
    make, cat, _ = panels
    shared = tmp_path / "cache" / "lsm-inspector"
    shared.mkdir(parents=True)
    shared.chmod(0o777)  # e.g. XDG_CACHE_HOME pointing at a shared folder someone prepared
    for start in (False, True):
        with pytest.raises(LSMError, match="writable by others"):
            make().status(cat.infos["room01_sim-a"], start=start)
    shared.chmod(0o700)
    (shared / "eval").symlink_to(tmp_path)
    with pytest.raises(LSMError, match="symbolic link"):
        make().status(cat.infos["room01_sim-a"], start=False)
    (shared / "eval").unlink()
    if ROOT:  # another user's folder (only root can make one for the test)
        (shared / "eval").mkdir()
        os.chown(shared / "eval", 4321, 4321)
        with pytest.raises(LSMError, match="owned by uid 4321"):
            make().status(cat.infos["room01_sim-a"], start=False)


def test_eval_cache_beside_the_maps_is_read_only_if_private(panels, tmp_path):
    make, cat, maps = panels
    legacy = tmp_path / "maps" / "_eval" / make().key()
    legacy.mkdir(parents=True)
    (legacy / "summary.json").write_text(json.dumps({"maps": [{"map": "room01_sim-a"}], "intra": []}))
    r = make().status(cat.infos["room01_sim-a"], start=False)
    assert r["status"] == "done" and r["source"] == "cache" and r["summary"]["n_maps"] == 1
    (tmp_path / "maps" / "_eval").chmod(0o777)  # anyone could have planted it: ignored
    assert make().status(cat.infos["room01_sim-a"], start=False)["status"] == "idle"
    assert not (tmp_path / "cache").exists()


def test_eval_computed_into_the_private_user_cache(panels, tmp_path):
    make, cat, maps = panels
    p = make()
    info = cat.infos["room01_sim-a"]
    assert p.status(info, start=True)["status"] in ("running", "done")
    t0 = time.time()
    while (r := p.status(info, start=False))["status"] == "running":
        assert time.time() - t0 < 300
        time.sleep(0.5)
    assert r["status"] == "done", r
    root = tmp_path / "cache" / "lsm-inspector"
    out = root / "eval" / p.key()
    assert Path(r["out_dir"]) == out and (out / "summary.json").is_file()
    assert [oct(d.stat().st_mode & 0o777) for d in (root, root / "eval")] == ["0o700", "0o700"]
    assert not (tmp_path / "maps" / "_eval").exists() and temps(root / "eval") == []
    again = make().status(info, start=False)  # a new server finds it without computing
    assert again["status"] == "done" and again["source"] == "cache"
