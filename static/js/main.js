/* LSM Inspector page: start-up and the wiring between the panels (ES modules, no build step, no CDN).

Start-up: the 3D view has started loading already (boot.js, the page's first script: viser's page,
its websocket and the map's points take the longest); meanwhile the schema, label set, maps and status from the server; the
widgets built from the schema at their defaults; then the state in the link (if any) applied to this
tab's fresh session: maps, camera, colouring, height cut, the query, and the presenter to follow.
*/

import { api, openEvents, SID } from "./api.js";
import { UI, on, parseLink, resetToDefaults, updateHash, linkString } from "./store.js";
import { buildForm, runQuery, showValues } from "./query.js";
import { renderResult } from "./metrics.js";
import { buildColourBar, renderLegend, setColour } from "./legend.js";
import { bindView, buildCutModes, fillPickers, setCut, setView, showPickers, showStatus } from "./view.js";
import { bindPlotTools, loadPanels, loadPanelsSoon } from "./plots.js";
import { loadClasses, markCurrent } from "./classes.js";
import { refreshEval } from "./distinctness.js";
import { renderPick, renderSelection } from "./voxels.js";
import { bindExports } from "./exports.js";
import { bindProjection, markPick, projectionSelection } from "./projection.js";
import { bindFollow, onFollowEvent, onQueryEvent, startFollowing } from "./follow.js";
import { $, toast, usePalette } from "./util.js";

// ------------------------------------------------------------------------------------------ wiring
on("result", ({ result, legend, moved }) => {
  renderResult(result);
  if (legend && result && result.legend) renderLegend(result.legend);
  markCurrent();
  if (!moved) { loadPanels(); loadClasses(); }  // a moving threshold redraws its panels once it stops
});
on("moved", () => loadPanelsSoon());
on("view", () => refreshEval());

function listen() {
  openEvents({
    pick: (d) => { renderPick(d); markPick(d); },
    selection: (s) => { renderSelection(s); projectionSelection(s); },
    camera: (c) => { UI.camera = c; updateHash(); },
    status: showStatus,
    job: (j) => {
      if (j.name === "eval" && j.status !== "running") refreshEval();
      if (j.name === "classes" && j.status !== "running") loadClasses();
    },
    query: onQueryEvent,
    follow: onFollowEvent,
  });
}

// ------------------------------------------------------------------------------------------ start-up
async function init() {
  let schema = null, schemaError = null;
  try {
    const [labels, maps, status, sch, sess] = await Promise.all([
      api("GET", "/api/labels"), api("GET", "/api/maps"), api("GET", "/api/status"),
      api("GET", "/api/schema").catch((e) => { schemaError = e; return null; }),
      api("GET", "/api/session").catch(() => null)]);
    schema = sch;
    UI.schema = schema;
    if (schema && schema.palette) usePalette(schema.palette);
    UI.labels = labels.labels;
    for (const m of maps.maps) UI.mapsById[m.id] = m;
    if (sess && sess.colour_by) UI.colourBy = sess.colour_by;
    fillPickers(maps);
    showStatus(status);
    if (maps.errors && maps.errors.length) toast("Some files could not be read: " + maps.errors.join("; "));
  } catch (e) { toast("Could not reach the server: " + e.message); return; }
  if (schemaError) toast("The server sent no query schema (/api/schema): " + schemaError.message);

  resetToDefaults();
  const h = parseLink(location.hash);
  if (h.errors.length) toast("Parts of the link were ignored: " + h.errors.join("; "));
  if (h.q) UI.text = h.q;
  if (h.mode) UI.mode = h.mode;
  Object.assign(UI.values, h.values);
  UI.mainId = h.map && UI.mapsById[h.map] ? h.map : $("#map-select").value;
  UI.compareId = h.cmp && UI.mapsById[h.cmp] && h.cmp !== UI.mainId ? h.cmp : null;

  buildForm();
  buildColourBar(schema ? schema.colour_modes || [] : []);
  buildCutModes(schema ? schema.cut_modes || [] : []);
  bindView(); bindExports(); bindPlotTools(); bindFollow(); bindProjection();
  showValues(); showPickers();

  listen();
  await setView();
  if (h.cam) {
    UI.camera = h.cam;
    try { await api("POST", "/api/camera", h.cam); } catch (e) { /* the viewer is not connected yet: its initial camera is the link's */ }
  }
  if (h.col && h.col !== UI.colourBy) {
    if (schema && (schema.colour_modes || []).includes(h.col)) await setColour(h.col);
    else toast(`Parts of the link were ignored: col: no colour mode "${h.col}"`);
  }
  if (h.hcut) await setCut(h.hcut);
  if (UI.text.trim()) await runQuery(); else updateHash();
  refreshEval();
  if (h.follow && h.follow !== SID) await startFollowing(h.follow);
  document.body.dataset.ready = "1";
}

// for the browser tests and the console
window.LSM = { UI, sid: SID, runQuery, linkString, loadPanels, loadClasses, refreshEval };
init();
