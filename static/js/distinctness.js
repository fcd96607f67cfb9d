/* The distinctness and resolution panels: figures of the shared `lsm eval` run over the loaded
maps (one background job for every tab; polled while it runs, redrawn when its `job` event ends).

While the run computes, its answer carries the panels that are ready (the intra-map ratios first,
then the W2 histograms and box plots from the pairs finished so far) and marks the others
`pending`; each panel's element says which it shows in `data-state` (pending | partial | final).
The bar only moves forward: answers to older requests (a poll and a view change overlap) are
dropped, and within a run the bar never goes below what it showed. */

import { api } from "./api.js";
import { UI } from "./store.js";
import { $, fmt, plotly } from "./util.js";
import { FONT, PLOT_CFG, emptyPlot } from "./plots.js";

const PLACE = { intra: "intra-plot", w2: "w2-plot", box: "box-plot", resolution: "res-plot" };
let timer = null;
let asked = 0;  // requests sent
let answered = 0;  // the newest request whose answer is drawn
let shown = 0;  // the bar's fraction in the running evaluation
let drawnPartial = null;  // the partial tables (sequence, group) whose figures are drawn

export async function refreshEval() {
  clearTimeout(timer);
  const seq = ++asked;
  let r;
  try { r = await api("POST", "/api/eval"); } catch (e) { if (seq > answered) $("#eval-sub").textContent = e.message; return; }
  if (seq < answered) return;  // a newer answer is drawn already
  answered = seq;
  const prog = $("#eval-progress");
  const ids = Object.values(PLACE);
  const mm = UI.mapsById[UI.mainId];
  if (r.status === "running") {
    shown = Math.max(shown, r.progress || 0);
    prog.classList.remove("hidden"); prog.querySelector(".bar").style.width = `${(shown * 100).toFixed(0)}%`;
    prog.dataset.progress = String(shown);
    prog.querySelector(".txt").textContent = `lsm eval ${(shown * 100).toFixed(0)}% · ${r.message || ""}`;
    const part = r.summary && r.summary.partial;
    $("#eval-sub").textContent = "computing in the background (once; cached per user)" +
      (part === "sets" ? " · intra-map ratios ready, W2 pairs running" : part === "w2" ? (r.summary.final_w2
        ? " · distinctness ready, queries at each cell size running" : " · W2 panels from the pairs finished so far") : "");
    const key = part ? `${r.summary.partial_seq}|${UI.mainId}` : null;
    if (r.figures && key !== drawnPartial) { drawnPartial = key; draw(r.figures, r.summary.final_w2 ? "final" : "partial", mm); }
    for (const id of ids) if (!$("#" + id).data && !r.figures) { emptyPlot(id, "computing…"); $("#" + id).dataset.state = "pending"; }
    timer = setTimeout(refreshEval, 1500);
    return;
  }
  shown = 0; drawnPartial = null;
  prog.classList.add("hidden");
  if (r.status === "error") { $("#eval-sub").textContent = "evaluation failed: " + r.error; for (const id of ids) emptyPlot(id, r.error); return; }
  if (r.status !== "done") { $("#eval-sub").textContent = r.message || ""; for (const id of ids) emptyPlot(id, r.message || "not available"); return; }
  const ms = (r.summary && r.summary.inter_summary || []).filter((x) => x.ratio != null)
    .map((x) => `${x.method}: median W2² non-matching / matching = ${fmt(x.ratio, 2)}`).join(" · ");
  $("#eval-sub").textContent = (r.source ? `lsm eval result (${r.source})` : "") + (ms ? " · " + ms : "");
  $("#eval-sub").title = r.out_dir ? `lsm eval output: ${r.out_dir}` : "";
  draw(r.figures || {}, "final", mm);
}

/** Draw the panels of ``figs`` (``state``: partial or final); a pending panel keeps its message. */
async function draw(figs, state, mm) {
  $("#w2-sub").textContent = mm ? `${mm.method} (${mm.encoder})` : "";
  for (const [k, id] of Object.entries(PLACE)) {
    const f = figs[k];
    const el = $("#" + id);
    if (f && f.pending) { if (!el.data) emptyPlot(id, f.pending); el.dataset.state = "pending"; continue; }
    // the intra panel of a partial answer is complete (every map's sets are done)
    el.dataset.state = k === "intra" ? "final" : state;
    if (!f || f.empty) { emptyPlot(id, (f && f.empty) || "not available for this map set"); continue; }
    // drop a "computing…" message; an existing plot must stay for Plotly.react (clearing its DOM
    // under Plotly leaves a blank panel on the next refresh)
    if (!el.data) el.innerHTML = "";
    const layout = Object.assign({}, f.layout || {}, { autosize: true, font: FONT, paper_bgcolor: "#fff", plot_bgcolor: "#fff" });
    // rows of text the figure puts above its plot (the intra means, one row per method; notes)
    const above = new Set((layout.annotations || []).filter((a) => a.yref === "paper" && a.y >= 1).map((a) => a.y.toFixed(3))).size;
    layout.margin = { l: 56, r: 14, t: (k === "box" ? 40 : 24) + 14 * above, b: k === "box" ? 120 : 118 };
    layout.legend = k === "box" ? Object.assign({}, layout.legend || {}, { font: { size: 10 } })
      : { orientation: "h", x: 0, xanchor: "left", y: -0.3, yanchor: "top", font: { size: 9.5 } };
    for (const ax of Object.keys(layout).filter((a) => /^xaxis\d*$/.test(a)))
      if (layout[ax].title) layout[ax].title = Object.assign({}, typeof layout[ax].title === "object" ? layout[ax].title : { text: layout[ax].title }, { standoff: 4, font: { size: 11 } });
    for (const ax of Object.keys(layout).filter((a) => /^[xy]axis\d*$/.test(a)))
      layout[ax] = Object.assign({ gridcolor: "#eef0f3", zerolinecolor: "#d0d4da" }, layout[ax]);
    await plotly();  // run once, when the first figure is drawn
    Plotly.react(id, f.data || [], layout, PLOT_CFG);
  }
}
