/* What a click (voxel pick) and a shift-drag (box selection) in this session's 3D view found:
both arrive as `pick` / `selection` events of the session. */

import { api } from "./api.js";
import { UI } from "./store.js";
import { $, esc, fmt, fmtInt, readable, toast } from "./util.js";

export function renderPick(d) {
  const el = $("#voxel-info");
  if (!d || !d.hit) { el.innerHTML = '<span class="k">No voxel under the cursor.</span>'; el.dataset.row = ""; return; }
  el.dataset.row = d.row; el.dataset.label = d.label || "";
  const near = (d.nearest_labels || []).map((n) => `<span class="chip" title="cosine similarity of this voxel's feature with the text of '${esc(readable(n.label))}'">${esc(readable(n.label))} <span class="mono">${fmt(n.similarity, 2)}</span></span>`).join("");
  const map = UI.mapsById[d.map_id];
  el.innerHTML = `<span><span class="k">voxel</span> <b>${esc(readable(d.label || "?"))}</b>${d.instance != null ? ` <span title="ground-truth instance id (highlighted in yellow; ${fmtInt(d.instance_size)} voxels)">#${d.instance}</span>` : ""}</span>
    ${d.rgb ? `<span title="voxel RGB"><span class="sw" style="background:${d.rgb}"></span> <span class="mono">${d.rgb}</span></span>` : ""}
    ${d.similarity != null ? `<span title="cosine similarity of the voxel feature with the query “${esc(d.query)}”"><span class="k">sim</span> <b class="mono">${fmt(d.similarity)}</b></span>` : ""}
    ${d.match != null ? `<span class="chip" style="background:${d.match ? "#ffe8d1" : "#dcecf7"}" title="in the current mask?">${d.match ? "match" : "no match"}</span>` : ""}
    <span title="five label names whose text embeddings are most similar to this voxel"><span class="k">nearest labels</span> ${near}</span>
    <span class="k mono" title="map, grid index (x, y, z) and metric centre (m)">${esc(map ? map.name : d.map_id)} [${d.index.join(", ")}] (${d.position.map((v) => v.toFixed(2)).join(", ")}) m</span>`;
}

export function renderSelection(s) {
  const el = $("#selection-info");
  if (!s) { el.classList.add("hidden"); return; }
  el.classList.remove("hidden");
  const what = s.source === "projection" ? "projector selection" : "box selection";
  let html = `<span><span class="k">${what}</span> <b>${fmtInt(s.n_selected)}</b> voxels</span>`;
  for (const m of s.maps) {
    if (s.maps.length > 1) html += `<span class="k">${esc(m.name)}:</span> <b>${fmtInt(m.n_selected)}</b>`;
    if (m.n_matches != null) html += `<span title="selected voxels in the query mask"><span class="k">matches</span> <b>${fmtInt(m.n_matches)}</b></span>`;
    if (m.metrics && m.metrics.f1 != null) html += `<span title="F1 of the query restricted to the selection"><span class="k">F1 in box</span> <b>${fmt(m.metrics.f1)}</b></span>`;
    html += (m.labels || []).slice(0, 8).map((l) => `<span class="chip" title="${fmtInt(l.count)} voxels"><span class="sw" style="background:${l.color}"></span>${esc(readable(l.label))} <span class="mono">${fmtInt(l.count)}</span></span>`).join("");
  }
  html += ` <button class="btn" id="clear-sel" title="Remove the selection box and the highlight"${UI.following ? " disabled" : ""}>clear</button>`;
  el.innerHTML = html;
  $("#clear-sel").addEventListener("click", async () => {
    try { await api("DELETE", "/api/selection"); el.classList.add("hidden"); } catch (e) { toast(e.message); }
  });
}
