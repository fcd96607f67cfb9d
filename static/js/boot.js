/* The first script of the page: start loading the 3D view (viser's page, its websocket, the map's points:
the slowest part of a first picture) before the rest of the page's scripts run and before its start-up
requests. A link's camera is the view's initial camera; the viewer's connection makes the tab's session and
shows its default map (main.js then shows the link's maps, if others). plotly.js (3.5 MB) is run only after
the view's start (or when a chart needs it first): parsed with the page, it held the main thread the
same-origin view shares for ~1.2 s of its first picture. */

import { linkCamera } from "./store.js";
import { $, plotly } from "./util.js";
import { loadViewer } from "./view.js";

const PLOTLY_AFTER_MS = 2500;  // after the view's page has loaded: its socket and first points come first

loadViewer(linkCamera(location.hash));
$("#viewer").addEventListener("load", () => setTimeout(() => plotly().catch(() => {}), PLOTLY_AFTER_MS), { once: true });
setTimeout(() => plotly().catch(() => {}), 4 * PLOTLY_AFTER_MS);  // whatever happens to the view
