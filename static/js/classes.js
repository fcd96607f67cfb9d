/* The per-class queryability table of the main map under the current mode and options (a
background job of this session: polled while it runs, redrawn when its `job` event ends). */

import { api } from "./api.js";
import { UI, optionOf } from "./store.js";
import { runQuery, showValues } from "./query.js";
import { $, $$, esc, fmt, fmtInt, readable } from "./util.js";

const COLS = [
  ["label", "label", "mpcat40 label"], ["n_true", "GT voxels", "voxels whose ground truth is this label"],
  ["n_pred", "matched", "voxels in the query's mask"], ["precision", "P", "precision = TP/(TP+FP)"],
  ["recall", "R", "recall = TP/(TP+FN)"], ["f1", "F1", "2TP/(2TP+FP+FN)"], ["iou", "IoU", "TP/(TP+FP+FN)"],
  ["ap", "AP", "average precision of the cosine score (threshold-free)"], ["best_f1", "F1*", "F1 at the F1-optimal cosine threshold (oracle)"],
  ["best_threshold", "t*", "the F1-optimal cosine threshold"],
];

let table = null, sort = { key: "f1", asc: false }, timer = null, loadId = 0;

export async function loadClasses() {
  clearTimeout(timer);
  const id = ++loadId;
  if (!UI.lastQuery) {  // no query (e.g. back from following a presenter): no table
    table = null; $("#classes-sub").textContent = ""; $("#classes-progress").classList.add("hidden");
    $("#classes-table thead").innerHTML = ""; $("#classes-table tbody").innerHTML = "";
    return;
  }
  let r;
  try { r = await api("GET", "/api/classes"); } catch (e) { $("#classes-sub").textContent = e.message; return; }
  if (id !== loadId) return;
  const prog = $("#classes-progress");
  if (r.status === "running") {
    prog.classList.remove("hidden"); prog.querySelector(".bar").style.width = `${(r.progress * 100).toFixed(0)}%`;
    prog.querySelector(".txt").textContent = `computing ${r.mode} per class · ${r.message}`;
    timer = setTimeout(loadClasses, 700);
    return;
  }
  prog.classList.add("hidden");
  if (r.status === "error") { $("#classes-sub").textContent = r.error; return; }
  if (r.rows) {
    table = r;
    const valid = r.rows.filter((x) => x.f1 != null);
    const macro = valid.length ? valid.reduce((a, x) => a + x.f1, 0) / valid.length : null;
    $("#classes-sub").textContent = `${UI.mapsById[r.map_id] ? UI.mapsById[r.map_id].name : r.map_id} · ${r.mode} mode · ${r.rows.length} labels · macro F1 ${fmt(macro)}`;
    $("#classes-sub").title = "Macro F1: mean over labels present in the map (methods.md §3.4)";
    renderClasses();
  }
}

function renderClasses() {
  const t = $("#classes-table"); const r = table; if (!r) return;
  const { key, asc } = sort;
  t.querySelector("thead").innerHTML = "<tr>" + COLS.map(([k, name, tip]) =>
    `<th data-k="${k}" title="${esc(tip)}" class="${k === key ? "sorted" + (asc ? " asc" : "") : ""}">${name}</th>`).join("") + "</tr>";
  $$("th", t).forEach((th) => th.addEventListener("click", () => {
    const k = th.dataset.k; sort = { key: k, asc: sort.key === k ? !sort.asc : k === "label" }; renderClasses();
  }));
  const rows = r.rows.slice().sort((a, b) => {
    const x = a[key], y = b[key];
    if (x == null && y == null) return 0; if (x == null) return 1; if (y == null) return -1;
    const c = typeof x === "string" ? x.localeCompare(y) : x - y; return asc ? c : -c;
  });
  const maxN = Math.max(...rows.map((x) => x.n_true), 1);
  t.querySelector("tbody").innerHTML = rows.map((x) => `<tr data-label="${esc(x.label)}" title="Query “${esc(readable(x.label))}”">
    <td><span class="sw" style="background:${x.color}"></span> ${esc(readable(x.label))}</td>
    <td><span class="bar" style="width:${(40 * x.n_true / maxN).toFixed(1)}px"></span>${fmtInt(x.n_true)}</td><td>${fmtInt(x.n_pred)}</td>
    ${["precision", "recall", "f1", "iou", "ap", "best_f1", "best_threshold"].map((k) => `<td class="${x[k] == null ? "na" : ""}">${fmt(x[k])}</td>`).join("")}</tr>`).join("");
  $$("tbody tr", t).forEach((tr) => tr.addEventListener("click", () => {
    if (UI.following) return;
    // a label's own ground truth: the default truth mode (auto) takes the query's label
    const gm = optionOf("gt.mode");
    if (gm) UI.values["gt.mode"] = gm.default;
    UI.text = readable(tr.dataset.label);
    showValues();
    runQuery();
  }));
  markCurrent();
}

/** Highlight the row of the label the current query is measured against. */
export function markCurrent() {
  const gl = (UI.lastQuery && UI.lastQuery.slots[0].gt_labels) || [];
  $$("#classes-table tbody tr").forEach((tr) => tr.classList.toggle("current", gl.length === 1 && tr.dataset.label === gl[0]));
}
