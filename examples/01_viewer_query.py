"""Show one map in the 3D viewer and colour a query's matches.

Runs a viser server on 127.0.0.1 (open the printed URL), queries the map for "sofa" and paints
matches orange and non-matches blue, then switches to the TP/FP/FN/TN colouring. The scene is
shown to every browser that opens the URL. Ctrl-C stops.

    python examples/01_viewer_query.py sample_maps/house00_vlmaps-sim_0.05.lsm.h5
"""

import sys
import time

from app.viewer import Viewer, colour_confusion, colour_match
from backend.encoders import resolve_encoder
from backend.io import read_map
from backend.query import QueryParams, resolve_truth, run

m = read_map(sys.argv[1] if len(sys.argv) > 1 else "sample_maps/house00_vlmaps-sim_0.05.lsm.h5")
res = run(m, QueryParams("sofa", mode="threshold", threshold=0.3), resolve_encoder(m))

viewer = Viewer()
scene = viewer.scene()  # one scene for every client
(cloud,) = scene.show([m], cut="auto")  # "auto" hides the ceiling
cloud.colors = colour_match(res.mask)
print(f"http://127.0.0.1:{viewer.port}  ({res.n_matches:,} of {m.n:,} voxels match 'sofa')")

time.sleep(10.0)
truth = resolve_truth(m, "sofa")
cloud.colors = colour_confusion(res.mask, truth.truth, truth.evaluated)
scene.set_camera("top")

try:
    while True:
        time.sleep(1.0)
except KeyboardInterrupt:
    viewer.stop()
