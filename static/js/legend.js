/* Colouring: the colour-mode toolbar (modes from the schema), the score range, and the legend or
colour bar on the 3D view.

The toolbar and the legend always show what the server reports it applied, never what was
clicked: requests go out one at a time, only the newest click waits, and an answer to a request
older than the newest one is dropped (UI.colourRequests counts them). Two quick clicks therefore
end with the toolbar, the legend and the server on the same mode.
*/

import { api } from "./api.js";
import { UI, updateHash } from "./store.js";
import { $, $$, esc, fmt, fmtInt, readable, toast } from "./util.js";

/** How a colour mode is labelled (presentation only; a mode missing here shows its name). */
const LOOK = {
  match: ["match", "Matches orange, non-matches blue", "Query mask"],
  score: ["score", "Heat map of the cosine similarity to the query", "Similarity"],
  gt: ["GT", "Ground-truth labels in the mpcat40 colours", "Ground truth (mpcat40)"],
  rgb: ["RGB", "Voxel RGB", "Voxel colour"],
  confusion: ["TP/FP", "TP green, FP red, FN purple, TN light grey (needs a ground truth)", "Against ground truth"],
};
const look = (m) => LOOK[m] || [m, m, m];

/** The toolbar buttons, one per colour mode the server offers. */
export function buildColourBar(colourModes) {
  $("#colour-by").innerHTML = colourModes.map((m) =>
    `<button type="button" data-v="${esc(m)}" title="${esc(look(m)[1])}">${esc(look(m)[0])}</button>`).join("");
  $$("#colour-by button").forEach((b) => b.addEventListener("click", () => setColour(b.dataset.v)));
  $("#score-range").addEventListener("change", () => {
    $("#fixed-range").classList.toggle("hidden", $("#score-range").value !== "fixed"); setColour("score");
  });
  $("#range-lo").addEventListener("change", () => setColour("score"));
  $("#range-hi").addEventListener("change", () => setColour("score"));
  showColourMode(UI.colourBy);
}

/** Mark the toolbar with the colour mode the server applies. */
function showColourMode(mode) {
  UI.colourBy = mode;
  $$("#colour-by button").forEach((b) => { b.classList.toggle("on", b.dataset.v === mode); b.classList.remove("pending"); });
  $("#colour-by").dataset.colourBy = mode;
  $("#score-range").classList.toggle("hidden", mode !== "score");
  $("#fixed-range").classList.toggle("hidden", mode !== "score" || $("#score-range").value !== "fixed");
}

let inflight = false, pending = null;

/** Ask the server to colour by `mode`; resolves once this request (or a newer one) is answered. */
export function setColour(mode) {
  const body = { colour_by: mode };
  if (mode === "score") {
    body.score_range = $("#score-range").value;
    if (body.score_range === "fixed") body.fixed_range = [Number($("#range-lo").value), Number($("#range-hi").value)];
  }
  const n = ++UI.colourRequests;
  $$("#colour-by button").forEach((b) => b.classList.toggle("pending", b.dataset.v === mode));
  document.body.dataset.colourState = "busy";
  return send({ n, body });
}

async function send(req) {
  if (inflight) { pending = req; return; }
  inflight = true;
  try {
    const leg = await api("POST", "/api/colour", req.body);
    if (req.n === UI.colourRequests) { renderLegend(leg); updateHash(); }
  } catch (e) {
    if (req.n === UI.colourRequests) { toast(e.message); showColourMode(UI.colourBy); }
  } finally {
    inflight = false;
    if (pending) { const p = pending; pending = null; await send(p); }
    else document.body.dataset.colourState = "idle";
  }
}

/** Draw a legend from the server (its colour mode becomes the toolbar's). */
export function renderLegend(leg) {
  const el = $("#legend");
  if (!leg) { el.innerHTML = ""; delete el.dataset.colourBy; return; }
  showColourMode(leg.requested || leg.colour_by);
  const both = UI.compareId && leg.colour_by !== "score" && leg.colour_by !== "rgb" ? " (both maps)" : "";
  let html = `<div class="title">${esc(look(leg.colour_by)[2])}${both}</div>`;
  if (leg.colorbar) {
    const cb = leg.colorbar;
    if (cb.range) $("#score-range").value = cb.range;
    html += `<div class="li" title="${esc(cb.label)}; range ${cb.range === "fixed" ? "fixed" : "per query: 1st to 99th percentile"}">${esc(cb.label)}</div>
      <div class="cbar" style="background:linear-gradient(90deg,${cb.stops.join(",")})"></div>
      <div class="cbar-ticks"><span>${fmt(cb.min)}</span><span>${fmt((cb.min + cb.max) / 2)}</span><span>${fmt(cb.max)}</span></div>`;
  }
  const items = leg.items || [];
  const shown = leg.colour_by === "gt" ? items.slice(0, 14) : items;
  for (const it of shown) {
    if (!it.color) { html += `<div class="li">${esc(it.label)}</div>`; continue; }
    html += `<div class="li" title="${esc(it.label)}${it.count != null ? ": " + fmtInt(it.count) + " voxels" : ""}"><span class="sw" style="background:${it.color}"></span>${esc(readable(it.label))}${it.count != null ? `<span class="n">${fmtInt(it.count)}</span>` : ""}</div>`;
  }
  if (leg.colour_by === "gt" && items.length > 14) html += `<div class="li"><span class="n">+ ${items.length - 14} more labels</span></div>`;
  if (leg.note) html += `<div class="note">${esc(leg.note)}</div>`;
  html += '<div class="li points" id="points-status"></div>';
  el.innerHTML = html;
  el.dataset.colourBy = leg.colour_by;
  renderPoints(leg.points || UI.points);
}

/** The point budget's line in the legend: "showing 500,000 of 2,500,000 voxels (overview)" when
the view draws a subsample; its data attributes carry the numbers (tests read them). */
export function renderPoints(p) {
  if (p) UI.points = p;
  const el = $("#points-status");
  if (!el || !p) return;
  el.dataset.shown = p.shown; el.dataset.total = p.total; el.dataset.overview = p.overview ? "1" : "0";
  el.textContent = p.overview
    ? `showing ${fmtInt(p.shown)} of ${fmtInt(p.total)} voxels (overview${p.detail ? `, ${fmtInt(p.detail)} refined` : ""})`
    : "";
  el.title = p.overview
    ? `The map has more voxels than the point budget (${fmtInt(p.budget)}): the view draws a subsample that keeps every label and every match, refined where you look. Picking and counts use every voxel.`
    : `Every voxel is drawn (point budget ${fmtInt(p.budget)})`;
  el.classList.toggle("hidden", !p.overview);
}
