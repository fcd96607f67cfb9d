/* The embedding projector: the main map's voxel features projected to 2D (PCA of a seeded
subsample, computed once on the server and cached), coloured by ground-truth label (the one
palette), by the current query's cosine score or by match, linked both ways to the 3D view:
a lasso or box in the plot selects every voxel of the map inside that region (POST
/api/projection/selection: the 3D view draws them in the selection colour, the selection line
under the view counts them); a voxel picked in 3D is marked in the plot (`pick` events).

A new query only fetches the subsample's scores (/api/projection/scores), never the coordinates,
and restyles the drawn points' colours (Plotly.restyle) instead of redrawing the plot. The scores
are asked for as the query is sent (`query-sent`; `after` = the token of the scores shown): the
server answers as soon as the new result exists, so they are in the page when the query's answer
arrives and the recolour makes no request after it. After the
first draw, every voxel's place (PCA places them all) is fetched once as float32 bytes
(/api/projection/coordinates), so a voxel picked in 3D is marked from the pick event alone, with
no request. On the software-WebGL page the 3D view's frames hold the main thread for 0.3-1 s each:
every request the panel waits for is a chance to wait behind one, so an update makes at most one.

The last update is on the card, for the tests and the time line: data-update-ms (its time in the
page: request + redraw), data-path (how it was drawn: "react" = a new plot, "restyle" = only the
colours or points changed, "mark" = the pick mark moved), data-requests (API requests it made),
data-done-at (when it ended, ms since the epoch), data-scores (the last scores: "ahead" = asked for
with the query, "after" = asked for after its answer). Nothing is fetched or drawn while the plot is
off screen (at least half of it must show).
*/

import { api, fetchFile } from "./api.js";
import { UI, on } from "./store.js";
import { $, colour, esc, fmt, fmtInt, plotly, readable, toast } from "./util.js";
import { FONT } from "./plots.js";

const PLOT = "proj-plot";
const CFG = { displaylogo: false, responsive: true, modeBarButtonsToRemove: ["toImage", "autoScale2d"] };
const P = { data: null, scores: null, by: "gt", method: "pca", pick: null, loading: null, dragmode: "lasso",
  selRev: 0, clearSel: false, visible: false, dirty: null, pickEvent: null,
  all: null,      // Float32Array (2N): every voxel's place, in map row order (null until fetched, or for UMAP)
  drawn: null,    // what the plot's traces are ("<map>|<method>|<shape>"): a recolour of the same shape restyles
  nreq: 0,        // API requests of the update under way
  token: null,    // the server's token of the result whose scores the page holds (0: none yet; null: unknown)
  ahead: null,    // {after, sent, promise} of the scores asked for while a query runs
  answer: null }; // the last query answer ("result" event): what asked-ahead scores must belong to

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
  P.serverMs = null; P.nreq += 1;
  try {
    const r = await api(method, path, body);
    if (r && r.timing_ms) P.serverMs = r.timing_ms.total;
    return r;
  } finally { P.requestMs = performance.now() - t; }
}

function done(t0, what, path) {
  const now = performance.now(), ms = now - t0;
  const card = $("#projection-card");
  card.dataset.updateMs = ms.toFixed(0);
  card.dataset.path = path;
  card.dataset.requests = String(P.nreq);
  card.dataset.doneAt = (performance.timeOrigin + now).toFixed(1);
  card.dataset.requestMs = (P.requestMs || 0).toFixed(0);
  card.dataset.serverMs = P.serverMs != null ? P.serverMs.toFixed(0) : "";
  card.dataset.updated = what;
  card.dataset.seq = String(Number(card.dataset.seq || 0) + 1);
  const srv = P.serverMs != null ? `, server ${P.serverMs.toFixed(0)} ms` : "";
  $("#proj-time").textContent = `${what} in ${ms.toFixed(0)} ms (request ${(P.requestMs || 0).toFixed(0)} ms${srv})`;
  $("#proj-time").title = "this panel's last update: from the request to the redrawn plot; request = the HTTP round trip, server = the work on the server";
  P.requestMs = 0; P.serverMs = null; P.nreq = 0;
}

/** Fetch the projection of the main map (cached on the server) and draw it. */
export async function loadProjection() {
  if (!window.Plotly) return;
  const t0 = performance.now();
  const want = `${UI.mainId}|${P.method}`;
  P.loading = want; P.nreq = 0;
  let d;
  try { d = await timed("GET", `/api/projection?method=${P.method}`); } catch (e) { P.loading = null; note(e.message); return; }
  if (P.loading !== want) return;  // a newer request is on its way
  P.data = d; P.scores = null; P.pick = null; P.all = null; P.token = null; P.ahead = null;
  $("#proj-desc").textContent = d.description + (d.explained ? ` · PC1 ${fmt(100 * d.explained[0], 1)}%, PC2 ${fmt(100 * d.explained[1], 1)}% of the variance` : "");
  fillMethods(d);
  if (P.by !== "gt" && UI.lastQuery && UI.lastQuery.query) await fetchScores();
  await draw(t0, "drawn");
  fetchCoordinates(d);
}

/** Every voxel's place in the plane (float32 bytes, map row order), once per projection: a pick is then
 * marked without a request. Not fetched for UMAP (it places its subsample only) or a very large map. */
async function fetchCoordinates(d) {
  const card = $("#projection-card");
  delete card.dataset.coordinates;
  if (!d.coordinates) return;
  const key = `${d.map_id}|${d.method}`;
  try {
    const r = await fetchFile(`/api/projection/coordinates?method=${d.method}`);
    const buf = await r.arrayBuffer();
    if (P.data !== d || decodeURIComponent(r.headers.get("X-LSM-Map") || "") !== d.map_id) return;  // a newer projection
    P.all = new Float32Array(buf);
    card.dataset.coordinates = `${key}|${P.all.length / 2}`;
  } catch (e) { P.all = null; }
}

/** Where map row ``row`` lies in the plane without asking the server: [x, y], or null if unknown here. */
function placeOf(row) {
  if (P.all && 2 * row + 1 < P.all.length) return [P.all[2 * row], P.all[2 * row + 1]];
  const rows = P.data.rows;
  let lo = 0, hi = rows.length;
  while (lo < hi) { const k = (lo + hi) >> 1; if (rows[k] < row) lo = k + 1; else hi = k; }
  return lo < rows.length && rows[lo] === row ? [P.data.x[lo], P.data.y[lo]] : null;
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

/** Scores asked for ahead that belong to the answer being drawn (the same query, the same matches). */
function fits(r, ahead) {
  const want = P.answer && P.answer.slots && P.answer.slots[0];
  return !!(r && r.token !== ahead.after && P.data && r.map_id === P.data.map_id && want
    && r.query === want.text && r.n_matches_map === want.n_matches);
}

function tookAhead(r, ahead) {
  P.scores = r; P.token = r.token; P.nreq = 1; P.requestMs = performance.now() - ahead.sent;
  P.serverMs = r.timing_ms ? r.timing_ms.total : null;
  $("#projection-card").dataset.scores = "ahead";
}

/** The current query's scores on the subsample: those asked for ahead if they fit the answer, else a request.
 * Returns "shown" when the ones asked for ahead are already drawn (nothing left to do). */
async function fetchScores() {
  const ahead = P.ahead;
  P.ahead = null;
  if (ahead) {  // asked for as the query was sent: usually here already, often drawn already
    const r = await ahead.promise.catch(() => null);
    if (fits(r, ahead)) {
      if (ahead.applied) return "shown";
      tookAhead(r, ahead);
      return "ahead";
    }
  }
  $("#projection-card").dataset.scores = "after";
  try { P.scores = await timed("GET", `/api/projection/scores?method=${P.method}`); P.token = P.scores.token; }
  catch (e) { P.scores = null; P.token = e.status === 409 ? 0 : null; note(e.message); }
  return "after";
}

/** A query ``text`` is being sent: ask for its scores now (the server answers once its result exists, before the
 * query's own answer, which waits for the 3D colours) and draw them the moment they come if they are that
 * query's; the answer then only confirms them (same matches) or, if not, asks again. */
function askAhead({ text } = {}) {
  if (!P.visible || !P.data || P.by === "gt" || P.token == null || P.busy || !window.Plotly) return;
  const after = P.token;
  const ahead = { after, text, sent: performance.now(), applied: false,
    promise: api("GET", `/api/projection/scores?method=${P.method}&after=${after}`) };
  P.ahead = ahead;
  ahead.promise.then((r) => {
    if (P.ahead !== ahead || P.busy || !P.data || r.map_id !== P.data.map_id || r.token === after || r.query !== text) return;
    tookAhead(r, ahead);
    ahead.applied = true;
    repaint(ahead.sent);
  }, () => {});  // a failed query: the recolour (if any) asks again
}

/** What the traces of the current colouring are: "gt" (one per label), "plain", "score" (one, coloured by
 * score) or "match" (non-matches, matches). */
const shapeOf = () => (P.by === "gt" || !P.scores ? (P.data.labels ? "gt" : "plain") : P.by);
const drawnKey = () => `${P.data.map_id}|${P.method}|${shapeOf()}`;

/** The points of the subsample split by the query's mask: [[non-match indices], [match indices]]. */
function byMatch(s) {
  const m = [], n = [];
  s.match.forEach((v, i) => (v ? m : n).push(i));
  return [n, m];
}
const take = (a, idx) => idx.map((i) => a[i]);

function traces() {
  const d = P.data, out = [];
  if (shapeOf() === "gt" || shapeOf() === "plain") {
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
    const [n, m] = byMatch(P.scores);
    for (const [idx, name, col] of [[n, "no match", colour("non-match")], [m, "match", colour("match")]])
      out.push({ type: "scattergl", mode: "markers", name: `${name} (${fmtInt(idx.length)})`, x: take(d.x, idx), y: take(d.y, idx),
        customdata: take(d.rows, idx), marker: { color: col, size: 3, opacity: 0.8 }, hovertemplate: `${name}<br>row %{customdata}<extra></extra>` });
  }
  if (P.by === "gt" || P.scores) note("Lasso or box: those voxels light up in the 3D view. Click a voxel in 3D: it is marked here.");
  return out;
}

/** The picked voxel's mark (a star in the 3D view's highlight colour) is an element over the plot, placed with
 * the axes' own data -> pixel conversion, not a plotly trace: restyling a trace re-renders the whole WebGL plot
 * (0.15-0.3 s of the page's main thread per pick on software WebGL), moving an element costs nothing. Placed
 * again after every redraw, zoom or pan (plotly_afterplot), hidden when the voxel lies outside the axes. */
function placeMark() {
  const el = $("#" + PLOT), mk = $("#proj-mark"), pk = P.pick, fl = el._fullLayout;
  const xa = fl && fl.xaxis, ya = fl && fl.yaxis;
  if (!pk || !el.data || !xa || !ya || !xa.l2p || !ya.l2p) { mk.classList.add("hidden"); delete mk.dataset.x; delete mk.dataset.y; return; }
  const px = xa.l2p(pk.x), py = ya.l2p(pk.y);
  const inside = px >= 0 && px <= xa._length && py >= 0 && py <= ya._length;
  mk.style.left = `${(xa._offset + px).toFixed(1)}px`;
  mk.style.top = `${(ya._offset + py).toFixed(1)}px`;
  mk.dataset.x = String(pk.x); mk.dataset.y = String(pk.y); mk.dataset.row = String(pk.row);
  mk.querySelector("title").textContent = `picked voxel (row ${pk.row})`;
  mk.classList.toggle("hidden", !inside);
}

async function draw(t0, what) {
  await plotly();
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
  P.drawn = drawnKey();
  placeMark();
  done(t0, what, "react");
}

/** Recolour after a new query or colour choice: only the subsample's scores come from the server; when the
 * plot already has this colouring's traces, only their colours (score) or points (match) are restyled. */
async function recolour() {
  if (!P.data) return loadProjection();
  const t0 = performance.now();
  P.nreq = 0;
  let got = null;
  if (P.by !== "gt") { P.busy = true; try { got = await fetchScores(); } finally { P.busy = false; } }
  if (got === "shown" && !P.clearSel) return;  // drawn when they came, ahead of the answer
  return repaint(t0);
}

/** Draw the current colouring: a restyle of the colours (score) or points (match) when the plot already has
 * this colouring's traces, else a new plot. */
async function repaint(t0) {
  const el = $("#" + PLOT), shape = shapeOf();
  if (!el.data || P.clearSel || P.drawn !== drawnKey() || (shape !== "score" && shape !== "match")) return draw(t0, "recoloured");
  const s = P.scores, d = P.data;
  if (shape === "score") {
    await Plotly.restyle(el, { "marker.color": [s.scores], "marker.cmin": [s.range[0]], "marker.cmax": [s.range[1]],
      text: [s.scores], name: [`cosine to “${s.query}”`] }, [0]);
  } else {
    const [n, m] = byMatch(s);
    await Plotly.restyle(el, { x: [take(d.x, n), take(d.x, m)], y: [take(d.y, n), take(d.y, m)],
      customdata: [take(d.rows, n), take(d.rows, m)], name: [`no match (${fmtInt(n.length)})`, `match (${fmtInt(m.length)})`] }, [0, 1]);
  }
  done(t0, "recoloured", "restyle");
}

/** Mark the voxel picked in the 3D view (a `pick` event of the session): its place comes from the voxels'
 * coordinates already in the page (no request; /api/projection/point only before they arrived), and only the
 * mark element moves (no plotly call). */
export async function markPick(d) {
  if (!P.visible) { P.pickEvent = d; return; }
  if (!P.data || !window.Plotly) return;
  const el = $("#" + PLOT), t0 = performance.now();
  P.nreq = 0;
  if (!d || !d.hit || d.map_id !== P.data.map_id) {
    if (P.pick) { P.pick = null; placeMark(); done(t0, "unmarked", "mark"); }
    return;
  }
  let xy = placeOf(d.row);
  if (!xy) {
    let p;
    try { p = await timed("GET", `/api/projection/point?method=${P.method}&map_id=${encodeURIComponent(d.map_id)}&row=${d.row}`); } catch (e) { return; }
    if (p.x == null) { note("The picked voxel is outside the UMAP subsample: it has no place in this plot."); return; }
    xy = [p.x, p.y];
  }
  P.pick = { row: d.row, x: xy[0], y: xy[1] };
  if (el.data) placeMark();  // only the mark moves
  else { await draw(t0, "drawn"); }
  $("#projection-card").dataset.pickRow = String(d.row);
  done(t0, "marked", "mark");
}

async function selected(ev) {
  if (!ev || !P.data) return;
  let poly = null;
  if (ev.range && ev.range.x) { const [x0, x1] = ev.range.x, [y0, y1] = ev.range.y; poly = [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]; }
  else if (ev.lassoPoints && ev.lassoPoints.x) poly = ev.lassoPoints.x.map((x, i) => [x, ev.lassoPoints.y[i]]);
  if (!poly || poly.length < 3) return;
  if (poly.length > 1000) { const k = Math.ceil(poly.length / 1000); poly = poly.filter((_, i) => i % k === 0); }
  const t0 = performance.now();
  const sel = { t0, done: false, sent: performance.now() };
  P.selecting = sel;
  try {
    P.nreq = 0;
    const r = await timed("POST", "/api/projection/selection", { polygon: poly, method: P.method });
    if (P.selecting === sel) P.selecting = null;
    if (!sel.done) { sel.done = true; showSelected(r.n_selected, r.scope, t0); }
    else { P.requestMs = 0; P.serverMs = null; P.nreq = 0; }  // ended by the event: this answer only confirms it
  } catch (e) { if (P.selecting === sel) P.selecting = null; toast(e.message); }
}

/** The panel's selection is done when its count is known: from the session's `selection` event (published
 * before the server draws the 3D overlay, whose software-WebGL frames may hold this page's main thread while
 * the POST's answer waits behind them) or from that answer, whichever comes first. */
function showSelected(n, scope, t0) {
  $("#projection-card").dataset.selected = String(n);
  note(scope === "map"
    ? `${fmtInt(n)} voxels of the map lie inside the region (every voxel, not only the plotted ones): lit in the 3D view.`
    : `${fmtInt(n)} plotted voxels inside the region: lit in the 3D view.`);
  done(t0, "selected", "select");
}

/** A `selection` event of the session: the one this panel's request made ends its update at once. */
export function projectionSelection(s) {
  const sel = P.selecting;
  if (!sel || sel.done || !s || s.source !== "projection") return;
  sel.done = true;
  P.requestMs = performance.now() - sel.sent; P.nreq = 1;
  showSelected(s.n_selected, P.method === "pca" ? "map" : "subsample", sel.t0);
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
    P.answer = result;
    if (P.by === "gt" || !P.visible) P.token = null;  // its scores are not fetched now: the token is stale
    if (!P.data || (result && result.main_id && result.main_id !== P.data.map_id)) { ensureLoaded(result && result.main_id); return; }
    // a new query clears the tab's selection: so does the plot (redrawn only if it has one, or shows scores)
    if (!moved && hasSelection()) { P.selRev += 1; P.clearSel = true; }
    if (P.by !== "gt" || P.clearSel) whenVisible("recolour");
  });
  on("view", () => ensureLoaded(UI.mainId));
  on("query-sent", askAhead);
  // plotly's own events, once the plot exists
  const hook = () => {
    if (!el.on) { setTimeout(hook, 300); return; }
    el.on("plotly_selected", selected);
    el.on("plotly_relayout", (r) => { if (r && r.dragmode) P.dragmode = r.dragmode; placeMark(); });
    el.on("plotly_afterplot", placeMark);
    el.on("plotly_deselect", () => api("DELETE", "/api/selection").catch(() => {}));
  };
  hook();
  watchVisibility();
}
