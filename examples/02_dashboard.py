"""Start the whole dashboard from Python (what `lsm serve` does) and drive it over its JSON API.

Each browser tab is a session: API calls name theirs in the ``X-LSM-Session`` header. This script
is one such "tab": it runs a query, and prints the link that opens the dashboard following it
(the page's Follow control does the same), so a browser shows the script's query live.

    python examples/02_dashboard.py sample_maps/
"""

import sys
import uuid

import httpx

from app.server.runner import Dashboard

with Dashboard(sys.argv[1:] or ["sample_maps/"], port=0) as dash:
    sid = uuid.uuid4().hex
    api = httpx.Client(base_url=dash.url, timeout=120, headers={"X-LSM-Session": sid})
    r = api.post("/api/query", json={"text": "sofa", "mode": "threshold", "threshold": 0.3}).json()
    slot = r["slots"][0]
    f1 = (slot["metrics"] or {}).get("f1")
    print(f"{slot['map']['name']}: {slot['n_matches']:,} matches" + (f", F1 {f1:.3f}" if f1 is not None else ""))
    print(f"open {dash.url}#follow={sid} to watch this session (Ctrl-C stops)")
    dash.wait()
