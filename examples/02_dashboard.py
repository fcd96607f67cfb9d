"""Start the whole dashboard from Python (what `lsm serve` does) and drive it over its JSON API.

    python examples/02_dashboard.py sample_maps/
"""

import sys

import httpx

from app.server.runner import Dashboard

with Dashboard(sys.argv[1:] or ["sample_maps/"], port=0) as dash:
    api = httpx.Client(base_url=dash.url, timeout=120)
    r = api.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3}).json()
    slot = r["slots"][0]
    print(f"{slot['map']['name']}: {slot['n_matches']:,} matches, F1 {slot['metrics']['f1']:.3f}")
    print(f"open {dash.url} (Ctrl-C stops)")
    dash.wait()
