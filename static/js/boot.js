/* The first script of the page: start loading the 3D view (viser's page, its websocket, the map's points:
the slowest part of a first picture) before the rest of the page's scripts run (plotly's 3.5 MB script is
parsed and run after this one) and before its start-up requests. A link's camera is the view's initial
camera; the viewer's connection makes the tab's session and shows its default map (main.js then shows the
link's maps, if others). */

import { linkCamera } from "./store.js";
import { loadViewer } from "./view.js";

loadViewer(linkCamera(location.hash));
