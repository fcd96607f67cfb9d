"""`lsm serve` as a user runs it: a real process, the page over HTTP, Ctrl-C stops it cleanly."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import httpx

from _server import make_room_map


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_starts_and_ctrl_c_frees_the_port(tmp_path):
    path = make_room_map(tmp_path / "room.lsm.h5")
    port = _free_port()
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    p = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", str(path), "--host", "127.0.0.1",
                          "--port", str(port), "--session-timeout", "600", "--max-sessions", "3"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        deadline = time.time() + 120
        ready = False
        while time.time() < deadline and p.poll() is None:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/status", timeout=2).json().get("ready"):
                    ready = True
                    break
            except (httpx.HTTPError, ValueError):
                pass
            time.sleep(0.3)
        assert ready, "dashboard never became ready"
        page = httpx.get(f"http://127.0.0.1:{port}/", timeout=5)
        assert page.status_code == 200 and "LSM Inspector" in page.text
        # --max-sessions 3: a fourth tab pushes out the least recently used one
        for k in range(4):
            r = httpx.get(f"http://127.0.0.1:{port}/api/session", headers={"X-LSM-Session": f"servetab{k:02d}"},
                          timeout=30)
            assert r.status_code == 200 and r.json()["id"] == f"servetab{k:02d}"
        assert httpx.get(f"http://127.0.0.1:{port}/api/status", timeout=5).json()["sessions"] == 3
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, out[-2000:]
    assert f"http://127.0.0.1:{port}/" in out and "stopped" in out
    with socket.socket() as s:  # the port is free again
        s.bind(("127.0.0.1", port))


def test_serve_rejects_bad_session_limits(tmp_path):
    path = make_room_map(tmp_path / "room.lsm.h5")
    for flag, value in (("--session-timeout", "0"), ("--max-sessions", "0")):
        p = subprocess.run([sys.executable, "-m", "app.cli", "serve", str(path), "--port", str(_free_port()),
                            flag, value], capture_output=True, text=True, timeout=120,
                           env={**os.environ, "HF_HUB_OFFLINE": "1"})
        assert p.returncode == 2 and flag in p.stderr, (p.returncode, p.stderr[-500:])
