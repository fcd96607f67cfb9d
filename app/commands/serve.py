"""`lsm serve [MAPS_OR_DIRS...]`: the interactive dashboard (FastAPI + viser + plotly) on one origin."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from backend.errors import LSMError

TOKEN_ENV = "LSM_INSPECTOR_TOKEN"  # the token without putting it on a command line (visible in `ps`)


def register(sub) -> None:
    p = sub.add_parser("serve", help="open the interactive dashboard",
                       description="Serve the dashboard: map picker, queries in four modes, a 3D view (viser), "
                                   "queryability and distinctness panels (plotly), exports. With no maps, serves "
                                   "the simulated sample set in sample_maps/ (generating it when missing).")
    p.add_argument("maps", nargs="*", help=".lsm.h5 maps or folders of them (default: sample_maps/)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1, this machine only; any other address requires "
                        "a token)")
    p.add_argument("--port", type=int, default=8000, help="port of the page (default 8000)")
    p.add_argument("--encoder", default=None, help="text encoder id (default: the one each map records)")
    p.add_argument("--force-encoder", action="store_true",
                   help="accept an encoder whose id differs from the map's (same dimension required)")
    p.add_argument("--eval", dest="eval_dir", default=None,
                   help="folder of an `lsm eval` run for the distinctness panels (default: computed on first need "
                        "and cached in the user's cache, ~/.cache/lsm-inspector/eval/)")
    p.add_argument("--points", type=int, default=None, metavar="N",
                   help="point budget of the 3D view: at most N voxels drawn per map (default 500000); a larger map "
                        "is drawn as an overview that keeps every label and every match, refined where you look "
                        "(height cut, box selection, zoom); picking and counts always use the whole map. Each tab "
                        "can change it in its view options")
    p.add_argument("--export-dir", default=None, help="folder for exports saved by the server (default ./exports)")
    p.add_argument("--session-timeout", type=float, default=1800.0, metavar="S",
                   help="drop a browser tab's session after S seconds without requests, viewer or event stream "
                        "(default 1800)")
    p.add_argument("--max-sessions", type=int, default=64, metavar="N",
                   help="at most N sessions (tabs) at once; the least recently used is dropped first (default 64)")
    p.add_argument("--token", default=None, metavar="T",
                   help="require token T of every request (default: $LSM_INSPECTOR_TOKEN if set, else none on "
                        "127.0.0.1 and on any other --host a random one, printed with the URL and kept in "
                        "~/.cache/lsm-inspector/token, mode 0600)")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="a host name the page may be reached by besides localhost and the --host address "
                        "(repeatable; other Host headers are refused, which stops DNS rebinding)")
    p.set_defaults(func=run)


def sample_dir() -> Path:
    here = Path.cwd() / "sample_maps"
    if here.is_dir():
        return here
    repo = Path(__file__).resolve().parents[2] / "sample_maps"
    return repo if repo.is_dir() else here


def ensure_samples(folder: Path) -> Path:
    if any(folder.glob("*.lsm.h5")):
        return folder
    try:
        from backend.samples import generate_samples
    except ImportError:
        raise LSMError("no maps given and the sample generator (backend.samples) is not installed; "
                       "pass .lsm.h5 maps or folders", path=folder) from None
    from app.progress import progress_bar

    print(f"lsm serve: no sample maps in {folder}; generating the simulated sample set (once) ...", file=sys.stderr)
    with progress_bar("sample maps") as progress:
        generate_samples(folder, progress=progress)
    return folder


def exposure(dash, host: str) -> str:
    """What binding a non-loopback ``host`` exposes, printed before the URL."""
    where = "every network interface of this machine" if host in ("0.0.0.0", "::", "") else f"the address {host}"
    kept = f" (kept in {dash.token_path}, readable by you only)" if dash.token_path else ""
    out = dash.services.export_dir.resolve()
    return (f"  WARNING: listening on {where}, port {dash.port}. Anyone who can reach it and has the token{kept} "
            f"can read the loaded maps (voxels, labels, colours, file names), run queries and evaluations, and "
            f"write exports into {out}. Every request needs the token; the Host header must be "
            f"localhost, {host if host not in ('0.0.0.0', '::', '') else 'an IP address, this host name'} or an "
            f"--allow-host name.")


def run(args) -> int:
    from app.server.runner import Dashboard
    from app.server.security import is_loopback

    from app.viewer import check_budget

    t0 = time.time()
    try:
        points = check_budget(args.points) if args.points is not None else None
    except LSMError as e:
        raise LSMError(e.detail, field="--points") from None
    maps = args.maps or [ensure_samples(sample_dir())]
    dash = Dashboard(maps, host=args.host, port=args.port, encoder=args.encoder, force_encoder=args.force_encoder,
                     eval_dir=args.eval_dir, export_dir=args.export_dir, session_timeout=args.session_timeout,
                     max_sessions=args.max_sessions, token=args.token or os.environ.get(TOKEN_ENV) or None,
                     allow_hosts=args.allow_host, points=points)
    infos = dash.services.catalogue.infos
    n = len(infos)
    sim = sum(i.header.simulated for i in infos.values())
    print(f"LSM Inspector: {n} map{'s' if n != 1 else ''}{f' ({sim} simulated)' if sim else ''}; "
          f"viewer on 127.0.0.1:{dash.viewer.port} (proxied under /viewer/); one session per browser tab", flush=True)
    if not is_loopback(args.host):
        print(exposure(dash, args.host), flush=True)
    print(f"  open {dash.login_url}   (API: {dash.url}docs; Ctrl-C stops)   [{time.time() - t0:.1f} s]", flush=True)
    try:
        dash.serve()
    except KeyboardInterrupt:
        pass
    print("lsm serve: stopped", file=sys.stderr)
    # Everything is stopped and both ports are free. Skip interpreter teardown: a native library's
    # static destructors (a C++ thread still joinable) intermittently abort the process there after a
    # clean stop, which would turn a clean Ctrl-C into exit code 134.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
