/* The query's charts: precision-recall curve of the cosine score and the similarity histogram
split GT+ / GT-; the PNG/SVG buttons of every chart and the plot style the other charts share. */

import { api } from "./api.js";
import { UI } from "./store.js";
import { $, $$, colour, debounce, esc, fmt, plotly, toast } from "./util.js";

export const PLOT_CFG = { displaylogo: false, responsive: true, modeBarButtonsToRemove: ["lasso2d", "select2d", "toImage"] };
export const FONT = { family: getComputedStyle(document.documentElement).getPropertyValue("--font"), size: 11, color: "#1f2933" };

export function emptyPlot(id, text) {
  const el = $("#" + id);
  if (window.Plotly) Plotly.purge(el);
  el.innerHTML = `<div class="empty">${esc(text)}</div>`;
}

function baseLayout(extra) {
  return Object.assign({ font: FONT, margin: { l: 46, r: 10, t: 10, b: 38 }, paper_bgcolor: "#fff", plot_bgcolor: "#fff",
    legend: { orientation: "h", y: -0.22, x: 0, font: { size: 10 } }, hoverlabel: { font: { size: 11 } } }, extra || {});
}

let panelsId = 0;

/** Fetch and draw the PR curve and the histogram of the current query (main map). */
export async function loadPanels() {
  try { await plotly(); } catch (e) { toast(e.message); return; }
  // the palette, as app.css has it: orange / blue only for GT+ / GT- voxels; the curve and the
  // threshold marks are neutral (green, red and purple mean TP, FP and FN in the 3D view)
  const ORANGE = colour("match"), BLUE = colour("non-match");
  const CURVE = "#222", F1STAR = "#444", OTSU = "#777";
  const id = ++panelsId;
  if (!UI.lastQuery) { for (const p of ["pr-plot", "hist-plot"]) if ($("#" + p).data) emptyPlot(p, "Run a query first."); return; }
  let p;
  try { p = await api("GET", "/api/panels?slot=0"); } catch (e) { return; }
  if (id !== panelsId) return;
  if (p.pr && p.pr.precision.length) {
    const pr = p.pr;
    const traces = [{ x: pr.recall, y: pr.precision, mode: "lines", name: `PR curve of the cosine score (AP ${fmt(pr.ap)})`, line: { color: CURVE, width: 2, shape: "hv" },
      customdata: pr.thresholds, hovertemplate: "t = %{customdata:.3f}<br>R %{x:.3f} · P %{y:.3f}<extra></extra>" }];
    traces.push({ x: [pr.best_recall], y: [pr.best_precision], mode: "markers", name: `F1-optimal t = ${fmt(pr.best_threshold)} (F1 ${fmt(pr.best_f1)})`,
      marker: { color: F1STAR, size: 11, symbol: "star" }, hovertemplate: "F1-optimal threshold %{text}<extra></extra>", text: [fmt(pr.best_threshold)] });
    if (p.otsu_point && p.otsu_point.recall != null) traces.push({ x: [p.otsu_point.recall], y: [p.otsu_point.precision], mode: "markers",
      name: `Otsu t = ${fmt(p.otsu)}`, marker: { color: OTSU, size: 9, symbol: "diamond-open", line: { width: 2 } }, hovertemplate: "Otsu threshold<extra></extra>" });
    if (p.current && p.current.recall != null) traces.push({ x: [p.current.recall], y: [p.current.precision], mode: "markers",
      name: p.current.threshold != null ? `current τ = ${fmt(p.current.threshold)}` : `current ${p.mode} mask`,
      marker: { color: "#000", size: 10, symbol: "circle-open", line: { width: 2 } }, hovertemplate: "current mask<br>R %{x:.3f} · P %{y:.3f}<extra></extra>" });
    if (!$("#pr-plot").data) $("#pr-plot").innerHTML = "";
    // the legend below the plot area, never over the curve
    Plotly.react("pr-plot", traces, baseLayout({ xaxis: { title: { text: "recall", standoff: 4 }, range: [0, 1.02] },
      yaxis: { title: { text: "precision", standoff: 4 }, range: [0, 1.02] }, margin: { l: 46, r: 10, t: 6, b: 38 + 16 * traces.length },
      legend: { orientation: "v", x: 0, xanchor: "left", y: -0.4, yanchor: "top", font: { size: 10 } } }), PLOT_CFG);
  } else emptyPlot("pr-plot", "The PR curve needs a ground truth: use a label name as the query or pick labels.");
  const h = p.hist, centres = h.edges.slice(0, -1).map((e, i) => (e + h.edges[i + 1]) / 2);
  const width = h.edges[1] - h.edges[0];
  const tr = [];
  if (h.pos) {
    tr.push({ x: centres, y: h.neg, type: "bar", name: "GT− voxels", marker: { color: BLUE }, opacity: 0.65, width, hovertemplate: "cos %{x:.3f}: %{y} GT− voxels<extra></extra>" });
    tr.push({ x: centres, y: h.pos, type: "bar", name: "GT+ voxels", marker: { color: ORANGE }, opacity: 0.75, width, hovertemplate: "cos %{x:.3f}: %{y} GT+ voxels<extra></extra>" });
  } else tr.push({ x: centres, y: h.all, type: "bar", name: "all voxels", marker: { color: "#7f7f7f" }, width });
  const shapes = [], ann = [];
  // each mark's label in its own row above the plot area: never on the bars, never on another mark
  const vline = (x, color, text, dash) => {
    if (x == null || !isFinite(x)) return;
    shapes.push({ type: "line", x0: x, x1: x, yref: "paper", y0: 0, y1: 1, line: { color, width: 1.5, dash } });
    ann.push({ x, yref: "paper", y: 1, yshift: 2 + 13 * ann.length, text, showarrow: false, font: { size: 10, color },
      xanchor: "center", yanchor: "bottom" });
  };
  // the server gives the current threshold only when the mask is a cut of this (cosine) axis
  if (p.current && p.current.threshold != null) vline(p.current.threshold, "#000", `τ ${fmt(p.current.threshold)}`, "solid");
  if (p.pr) vline(p.pr.best_threshold, F1STAR, `F1* ${fmt(p.pr.best_threshold)}`, "dash");
  vline(p.otsu, OTSU, `Otsu ${fmt(p.otsu)}`, "dot");
  if (!$("#hist-plot").data) $("#hist-plot").innerHTML = "";
  Plotly.react("hist-plot", tr, baseLayout({ barmode: "overlay", bargap: 0, shapes, annotations: ann, margin: { l: 46, r: 10, t: 6 + 13 * ann.length, b: 38 },
    xaxis: { title: { text: "cosine similarity to the query", standoff: 4 } }, yaxis: { title: { text: "voxels", standoff: 4 }, type: "log" } }), PLOT_CFG);
}

export const loadPanelsSoon = debounce(loadPanels, 250);

// the file name of each chart's download, and whether the chart depends on the current query
// (only those carry the query in the name)
const CHART_FILES = { "pr-plot": ["pr_curve", true], "hist-plot": ["score_histogram", true], "proj-plot": ["projection", false],
  "intra-plot": ["intra_ratios", false], "w2-plot": ["w2_histograms", false], "res-plot": ["f1_vs_cell_size", false],
  "box-plot": ["w2_labels", false] };

export function plotFilename(id) {
  const [name, byQuery] = CHART_FILES[id] || [id.replace("-plot", ""), false];
  const q = byQuery && UI.lastQuery && UI.lastQuery.query ? "_" + UI.lastQuery.query.text.replace(/[^A-Za-z0-9]+/g, "-") : "";
  return name + q;
}

function downloadPlot(id, format) {
  const el = $("#" + id);
  if (!el || !el.data) { toast("Nothing to download yet"); return; }
  if (window.Plotly) Plotly.downloadImage(el, { format, filename: plotFilename(id), width: el.clientWidth * 2 > 600 ? 900 : 600, height: 500 });
}

/** PNG and SVG buttons in the corner of every chart. */
export function bindPlotTools() {
  $$(".plot-tools").forEach((el) => {
    el.classList.add("ro-ok");
    const id = el.dataset.plot;
    for (const f of ["png", "svg"]) {
      const btn = document.createElement("button"); btn.textContent = f.toUpperCase(); btn.title = `Download this chart as ${f.toUpperCase()}`;
      btn.addEventListener("click", () => downloadPlot(id, f)); el.appendChild(btn);
    }
  });
}
