/* The embedding projector: the main map's voxel features projected to 2D (PCA of a seeded
subsample, computed once on the server and cached), coloured by ground-truth label (the one
palette), by the current query's cosine score or by match, linked both ways to the 3D view:
a lasso or box in the plot selects every voxel of the map inside that region (POST
/api/projection/selection: the 3D view draws them in the selection colour, the selection line
under the view counts them); a voxel picked in 3D is marked in the plot (`pick` events).

A new query only fetches the subsample's scores (/api/projection/scores), never the coordinates.
The last update's time (request + redraw) is on the card (data-update-ms), for the tests. Nothing
is fetched or drawn while the plot is off screen (at least half of it must show).
*/

import { api } from "./api.js";
import { UI, on } from "./store.js";
import { $, colour, esc, fmt, fmtInt, readable, toast } from "./util.js";
import { FONT } from "./plots.js";

const PLOT = "proj-plot";
const CFG = { displaylogo: false, responsive: true, modeBarButtonsToRemove: ["toImage", "autoScale2d"] };
const P = { data: null, scores: null, by: "gt", method: "pca", pick: null, loading: null, dragmode: "lasso",
  selRev: 0, clearSel: false, visible: false, dirty: null, pickEvent: null };

/** Work for the plot runs only while it is on screen (a tab that never scrolls to the projector asks the
 * server for nothing and draws nothing: a drawn plot slowed the page's other updates on software WebGL).
 * Off screen, the latest wish is kept: "load" (a new map or method) or "recolour" (a new query). */
function whenVisible(kind) {
  if (P.visible) return kind === "load" ? loadProjection() : recolour();
  P.dirty = P.dirty === "load" || kind === "load" || !P.data ? "load" : "recolour";
  if (P.dirty === "load") $("#proj-desc").textContent = "The projection is drawn when this panel is in view (scroll down).";
}

function watchVisibility() {
  const io = new IntersectionObserver((entries) => {
    P.visible = entries[entries.length - 1].intersectionRatio >= 0.5;
    if (!P.visible) return;
    const kind = P.dirty, pick = P.pickEvent;
    P.dirty = null; P.pickEvent = null;
    const work = kind === "load" ? loadProjection() : kind === "recolour" ? recolour() : Promise.resolve();
    work.then(() => { if (pick) markPick(pick); });
  }, { threshold: [0, 0.5, 1] });
  io.observe($("#" + PLOT));
}

const note = (t) => { $("#proj-note").textContent = t; };

/** Time an API call of the panel (kept for the time line: request vs. redraw). */
async function timed(method, path, body) {
  const t = performance.now();
  P.serverMs = null;
  try {
    const r = await api(method, path, body);
    if (r && r.timing_ms) P.serverMs = r.timing_ms.total;
    return r;
  } finally { P.requestMs = performance.now() - t; }
}

function done(t0, what) {
  const ms = performance.now() - t0;
  const card = $("#projection-card");
  card.dataset.updateMs = ms.toFixed(0);
  card.dataset.requestMs = (P.requestMs || 0).toFixed(0);
  card.dataset.serverMs = P.serverMs != null ? P.serverMs.toFixed(0) : "";
  card.dataset.updated = what;
  card.dataset.seq = String(Number(card.dataset.seq || 0) + 1);
  const srv = P.serverMs != null ? `, server ${P.serverMs.toFixed(0)} ms` : "";
  $("#proj-time").textContent = `${what} in ${ms.toFixed(0)} ms (request ${(P.requestMs || 0).toFixed(0)} ms${srv})`;
  $("#proj-time").title = "this panel's last update: from the request to the redrawn plot; request = the HTTP round trip, server = the work on the server";
  P.requestMs = 0; P.serverMs = null;
}

/** Fetch the projection of the main map (cached on the server) and draw it. */
export async function loadProjection() {
  if (!window.Plotly) return;
  const t0 = performance.now();
  const want = `${UI.mainId}|${P.method}`;
  P.loading = want;
  let d;
  try { d = await timed("GET", `/api/projection?method=${P.method}`); } catch (e) { P.loading = null; note(e.message); return; }
  if (P.loading !== want) return;  // a newer request is on its way
  P.data = d; P.scores = null; P.pick = null;
  $("#proj-desc").textContent = d.description + (d.explained ? ` · PC1 ${fmt(100 * d.explained[0], 1)}%, PC2 ${fmt(100 * d.explained[1], 1)}% of the variance` : "");
  fillMethods(d);
  if (P.by !== "gt" && UI.lastQuery && UI.lastQuery.query) await fetchScores();
  await draw(t0, "drawn");
}

/** The method picker from the server's list (the ones this installation cannot run are disabled). */
function fillMethods(d) {
  const sel = $("#proj-method");
  if (sel.options.length === d.methods.length) return;
  sel.innerHTML = "";
  for (const m of d.methods) {
    const ok = d.available_methods.includes(m);
    const o = new Option(m === "pca" ? "PCA" : `${m.toUpperCase()}${ok ? "" : " (needs the optional package)"}`, m);
    o.disabled = !ok; sel.appendChild(o);
  }
  sel.value = P.method;
}

/** Load the projection of ``mapId`` unless it is shown or on its way (a map change sends "result" and "view"). */
function ensureLoaded(mapId) {
  if (P.loading !== `${mapId || UI.mainId}|${P.method}`) whenVisible("load");
}

async function fetchScores() {
  try { P.scores = await timed("GET", `/api/projection/scores?method=${P.method}`); } catch (e) { P.scores = null; note(e.message); }
}

function traces() {
  const d = P.data, out = [];
  if (P.by === "gt" || !P.scores) {
    if (P.by !== "gt") note("Run a query to colour by its score; showing ground-truth labels.");
    if (d.labels) {
      const groups = {};
      d.labels.forEach((l, i) => (groups[l] = groups[l] || []).push(i));
      for (const it of d.legend) {
        const idx = groups[it.id] || [];
        out.push({ type: "scattergl", mode: "markers", name: `${readable(it.label)} (${fmtInt(it.count)})`,
          x: idx.map((i) => d.x[i]), y: idx.map((i) => d.y[i]), customdata: idx.map((i) => d.rows[i]),
          marker: { color: it.color, size: 3, opacity: 0.8 }, hovertemplate: `${esc(readable(it.label))}<br>row %{customdata}<extra></extra>` });
      }
    } else {
      out.push({ type: "scattergl", mode: "markers", name: "voxels", x: d.x, y: d.y, customdata: d.rows,
        marker: { color: "#7f7f7f", size: 3 }, hovertemplate: "row %{customdata}<extra></extra>" });
    }
  } else if (P.by === "score") {
    const s = P.scores;
    out.push({ type: "scattergl", mode: "markers", name: `cosine to “${s.query}”`, x: d.x, y: d.y, customdata: d.rows, text: s.scores,
      marker: { color: s.scores, colorscale: "Viridis", cmin: s.range[0], cmax: s.range[1], size: 3, opacity: 0.85,
        colorbar: { title: { text: "cosine", side: "right", font: { size: 10 } }, thickness: 10, len: 0.8, tickfont: { size: 9 } } },
      hovertemplate: "cos %{text:.3f}<br>row %{customdata}<extra></extra>", showlegend: false });
  } else {
    const s = P.scores, m = [], n = [];
    s.match.forEach((v, i) => (v ? m : n).push(i));
    for (const [idx, name, col] of [[n, "no match", colour("non-match")], [m, "match", colour("match")]])
      out.push({ type: "scattergl", mode: "markers", name: `${name} (${fmtInt(idx.length)})`, x: idx.map((i) => d.x[i]), y: idx.map((i) => d.y[i]),
        customdata: idx.map((i) => d.rows[i]), marker: { color: col, size: 3, opacity: 0.8 }, hovertemplate: `${name}<br>row %{customdata}<extra></extra>` });
  }
  if (P.by === "gt" || P.scores) note("Lasso or box: those voxels light up in the 3D view. Click a voxel in 3D: it is marked here.");
  const pk = P.pick;
  out.push(pickTrace(pk));
  return out;
}

/** The picked voxel's mark: the 3D view's highlight colour, never dimmed by a selection in the plot; a gl trace
 * like the points (plotly draws gl traces above the svg ones). */
function pickTrace(pk) {
  return { type: "scattergl", mode: "markers", name: "picked voxel", x: pk ? [pk.x] : [], y: pk ? [pk.y] : [],
    marker: { symbol: "star", size: 17, color: colour("highlight") || "#ffd700", line: { width: 1.5, color: "#000" } },
    unselected: { marker: { opacity: 1 } }, selected: { marker: { opacity: 1 } }, hoverinfo: "skip", showlegend: !!pk };
}

async function draw(t0, what) {
  const el = $("#" + PLOT);
  if (!el.data) el.innerHTML = "";
  const layout = { font: FONT, margin: { l: 34, r: 8, t: 6, b: 30 }, paper_bgcolor: "#fff", plot_bgcolor: "#fff",
    dragmode: P.dragmode, uirevision: `${P.data.map_id}|${P.method}`, selectionrevision: `${P.data.map_id}|${P.method}|${P.selRev}`,
    hovermode: "closest",
    xaxis: { title: { text: P.method === "pca" ? "PC1" : "UMAP 1", standoff: 2 }, zeroline: false, gridcolor: "#eef0f3" },
    yaxis: { title: { text: P.method === "pca" ? "PC2" : "UMAP 2", standoff: 2 }, zeroline: false, gridcolor: "#eef0f3" },
    legend: { font: { size: 9 }, itemsizing: "constant", x: 1, xanchor: "right", y: 1, bgcolor: "rgba(255,255,255,.75)" } };
  if (P.clearSel) { layout.selections = []; P.clearSel = false; }
  await Plotly.react(el, traces(), layout, CFG);
  done(t0, what);
}

/** Recolour after a new query or colour choice: only the subsample's scores come from the server. */
async function recolour() {
  if (!P.data) return loadProjection();
  const t0 = performance.now();
  if (P.by !== "gt") await fetchScores();
  await draw(t0, "recoloured");
}

/** Mark the voxel picked in the 3D view (a `pick` event of the session). */
export async function markPick(d) {
  if (!P.visible) { P.pickEvent = d; return; }
  if (!P.data || !window.Plotly) return;
  if (!d || !d.hit || d.map_id !== P.data.map_id) { if (P.pick) { P.pick = null; await draw(performance.now(), "unmarked"); } return; }
  const t0 = performance.now();
  let p;
  try { p = await timed("GET", `/api/projection/point?method=${P.method}&map_id=${encodeURIComponent(d.map_id)}&row=${d.row}`); } catch (e) { return; }
  if (p.x == null) { note("The picked voxel is outside the UMAP subsample: it has no place in this plot."); return; }
  P.pick = p;
  const el = $("#" + PLOT);
  if (el.data) await Plotly.restyle(el, { x: [[p.x]], y: [[p.y]], showlegend: true }, [el.data.length - 1]);  // only the mark moves
  else await draw(t0, "drawn");
  $("#projection-card").dataset.pickRow = String(p.row);
  done(t0, "marked");
}

async function selected(ev) {
  if (!ev || !P.data) return;
  let poly = null;
  if (ev.range && ev.range.x) { const [x0, x1] = ev.range.x, [y0, y1] = ev.range.y; poly = [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]; }
  else if (ev.lassoPoints && ev.lassoPoints.x) poly = ev.lassoPoints.x.map((x, i) => [x, ev.lassoPoints.y[i]]);
  if (!poly || poly.length < 3) return;
  if (poly.length > 1000) { const k = Math.ceil(poly.length / 1000); poly = poly.filter((_, i) => i % k === 0); }
  const t0 = performance.now();
  try {
    const r = await timed("POST", "/api/projection/selection", { polygon: poly, method: P.method });
    const card = $("#projection-card");
    card.dataset.selected = String(r.n_selected);
    note(r.scope === "map"
      ? `${fmtInt(r.n_selected)} voxels of the map lie inside the region (every voxel, not only the plotted ones): lit in the 3D view.`
      : `${fmtInt(r.n_selected)} plotted voxels inside the region: lit in the 3D view.`);
    done(t0, "selected");
  } catch (e) { toast(e.message); }
}

function hasSelection() {
  const el = $("#" + PLOT);
  return !!(el.layout && (el.layout.selections || []).length) || !!(el.data && el.data.some((t) => t.selectedpoints));
}

export function bindProjection() {
  $("#proj-colour").addEventListener("change", (e) => { P.by = e.target.value; whenVisible("recolour"); });
  $("#proj-method").addEventListener("change", (e) => { P.method = e.target.value; whenVisible("load"); });
  const el = $("#" + PLOT);
  on("result", ({ result, moved }) => {
    if (!P.data || (result && result.main_id && result.main_id !== P.data.map_id)) { ensureLoaded(result && result.main_id); return; }
    // a new query clears the tab's selection: so does the plot (redrawn only if it has one, or shows scores)
    if (!moved && hasSelection()) { P.selRev += 1; P.clearSel = true; }
    if (P.by !== "gt" || P.clearSel) whenVisible("recolour");
  });
  on("view", () => ensureLoaded(UI.mainId));
  // plotly's own events, once the plot exists
  const hook = () => {
    if (!el.on) { setTimeout(hook, 300); return; }
    el.on("plotly_selected", selected);
    el.on("plotly_relayout", (r) => { if (r && r.dragmode) P.dragmode = r.dragmode; });
    el.on("plotly_deselect", () => api("DELETE", "/api/selection").catch(() => {}));
  };
  hook();
  watchVisibility();
}
