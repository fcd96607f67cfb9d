/* The distinctness and resolution panels: figures of the shared `lsm eval` run over the loaded
maps (one background job for every tab; polled while it runs, redrawn when its `job` event ends). */

import { api } from "./api.js";
import { UI } from "./store.js";
import { $, fmt } from "./util.js";
import { FONT, PLOT_CFG, emptyPlot } from "./plots.js";

const PLACE = { intra: "intra-plot", w2: "w2-plot", box: "box-plot", resolution: "res-plot" };
let timer = null;

export async function refreshEval() {
  clearTimeout(timer);
  let r;
  try { r = await api("POST", "/api/eval"); } catch (e) { $("#eval-sub").textContent = e.message; return; }
  const prog = $("#eval-progress");
  const ids = Object.values(PLACE);
  if (r.status === "running") {
    prog.classList.remove("hidden"); prog.querySelector(".bar").style.width = `${(r.progress * 100).toFixed(0)}%`;
    prog.querySelector(".txt").textContent = `lsm eval ${(r.progress * 100).toFixed(0)}% · ${r.message || ""}`;
    $("#eval-sub").textContent = "computing in the background (once; cached beside the maps)";
    for (const id of ids) if (!$("#" + id).data) emptyPlot(id, "computing…");
    timer = setTimeout(refreshEval, 1500);
    return;
  }
  prog.classList.add("hidden");
  if (r.status === "error") { $("#eval-sub").textContent = "evaluation failed: " + r.error; for (const id of ids) emptyPlot(id, r.error); return; }
  if (r.status !== "done") { $("#eval-sub").textContent = r.message || ""; for (const id of ids) emptyPlot(id, r.message || "not available"); return; }
  const mm = UI.mapsById[UI.mainId];
  $("#w2-sub").textContent = mm ? `${mm.method} (${mm.encoder})` : "";
  const ms = (r.summary && r.summary.inter_summary || []).filter((x) => x.ratio != null)
    .map((x) => `${x.method}: median W2² non-matching / matching = ${fmt(x.ratio, 2)}`).join(" · ");
  $("#eval-sub").textContent = (r.source ? `lsm eval result (${r.source})` : "") + (ms ? " · " + ms : "");
  $("#eval-sub").title = r.out_dir ? `lsm eval output: ${r.out_dir}` : "";
  const figs = r.figures || {};
  for (const [k, id] of Object.entries(PLACE)) {
    const f = figs[k];
    if (!f || f.empty) { emptyPlot(id, (f && f.empty) || "not available for this map set"); continue; }
    const el = $("#" + id);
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
    Plotly.react(id, f.data || [], layout, PLOT_CFG);
  }
}
