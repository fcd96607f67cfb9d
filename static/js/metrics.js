/* The metrics card, the match count on the 3D view, and the warning when a mask covers most of
the map (a slot's `warning`: over half of the voxels match, which says little about the query). */

import { UI } from "./store.js";
import { $, esc, fmt, fmtInt, readable } from "./util.js";

const EMPTY = '<p class="hint">Run a query to see precision, recall, F1 and IoU against the ground truth.</p>';

/** Show a QueryResponse (or nothing when `r` has no query). */
export function renderResult(r) {
  UI.lastQuery = r && r.query ? r : null;
  document.body.dataset.queryState = "done";
  const main = r && r.slots && r.slots[0];
  if (!UI.lastQuery || !main || main.n_matches == null) {
    $("#match-box").classList.add("hidden");
    $("#n-matches").dataset.n = "";
    $("#metrics-sub").textContent = "";
    $("#metrics-body").innerHTML = EMPTY;
    $("#gt-note").textContent = "";
    renderWarning(null);
    return;
  }
  const nm = $("#n-matches");
  nm.textContent = fmtInt(main.n_matches); nm.dataset.n = main.n_matches;
  nm.dataset.query = main.text || ""; nm.dataset.mode = main.mode || "";
  $("#n-voxels").textContent = fmtInt(main.n_voxels);
  $("#match-box").classList.remove("hidden");
  $("#match-box").title = `Voxels in the mask of “${main.text}” (${main.mode} mode) on ${main.map.name}` +
    (r.slots[1] ? `\nCompare map ${r.slots[1].map.name}: ${fmtInt(r.slots[1].n_matches)} matches` : "") +
    (r.timing_ms && r.timing_ms.total ? `\nserver time ${r.timing_ms.total.toFixed(0)} ms` : "");
  renderMetrics(r);
  renderWarning(r);
  $("#gt-note").textContent = main.gt_labels ? `Ground truth: ${main.gt_labels.map(readable).join(", ")}` : (main.gt_note || "");
}

function renderWarning(r) {
  const el = $("#mask-warning");
  const slots = (r && r.slots || []).filter((s) => s.warning);
  if (!slots.length) { el.classList.add("hidden"); el.textContent = ""; return; }
  el.innerHTML = slots.map((s) => `<div>⚠ ${r.slots.length > 1 ? `<b>${esc(s.map.name)}</b>: ` : ""}${esc(s.warning)}</div>`).join("");
  el.classList.remove("hidden");
}

function renderMetrics(r) {
  const q = r.query;
  $("#metrics-sub").textContent = q ? `“${q.text}” · ${q.mode}` : "";
  let html = "";
  for (const s of r.slots) {
    const m = s.metrics;
    if (r.slots.length > 1) html += `<div class="slotname"><span class="sw" style="background:${s === r.slots[0] ? "#374151" : "#9ca3af"}"></span>${esc(s.map.name)}</div>`;
    if (s.warning) html += `<p class="warn" title="${esc(s.warning)}">⚠ ${esc(s.warning)}</p>`;
    if (!m) { html += `<p class="hint">${esc(s.gt_note || "no ground truth")} · ${fmtInt(s.n_matches)} matches</p>`; continue; }
    html += `<div class="big4">
      <div class="m" title="Precision = TP / (TP + FP): the share of matched voxels that are correct"><div class="v" data-metric="precision">${fmt(m.precision)}</div><div class="l">precision</div></div>
      <div class="m" title="Recall = TP / (TP + FN): the share of ground-truth voxels that were matched"><div class="v" data-metric="recall">${fmt(m.recall)}</div><div class="l">recall</div></div>
      <div class="m" title="F1 = 2TP / (2TP + FP + FN)"><div class="v" data-metric="f1">${fmt(m.f1)}</div><div class="l">F1</div></div>
      <div class="m" title="IoU = TP / (TP + FP + FN)"><div class="v" data-metric="iou">${fmt(m.iou)}</div><div class="l">IoU</div></div>
    </div>
    <div class="counts">
      <div title="True positives: matched voxels whose ground truth is positive (voxel count)"><span class="sw" style="background:var(--tp)"></span> TP<b>${fmtInt(m.tp)}</b></div>
      <div title="False positives: matched voxels whose ground truth is negative (voxel count)"><span class="sw" style="background:var(--fp)"></span> FP<b>${fmtInt(m.fp)}</b></div>
      <div title="False negatives: ground-truth voxels not matched (voxel count)"><span class="sw" style="background:var(--fn)"></span> FN<b>${fmtInt(m.fn)}</b></div>
      <div title="True negatives: evaluated voxels neither matched nor positive (voxel count; used by no headline metric)"><span class="sw" style="background:var(--tn)"></span> TN<b>${fmtInt(m.tn)}</b></div>
    </div>
    <div class="gt" title="Void and unlabeled voxels are excluded unless 'include void' is on">GT: ${esc((s.gt_labels || []).map(readable).join(", "))} · ${fmtInt(s.n_matches)} matched voxels</div>`;
  }
  $("#metrics-body").innerHTML = html || '<p class="hint">No result.</p>';
}
