/* The query form: mode picker and option widgets built from the schema, the ground truth card,
running a query and moving a mode's threshold.

Widgets by option type: choice -> select, bool -> checkbox, float/int -> number input (or a
slider when a mode moves the option without re-running: the schema's `movable`), texts -> a
comma-separated list. An option is shown only while a mode that lists it is picked. A new mode
or option in backend.query appears here without editing the page.
*/

import { api } from "./api.js";
import {
  UI, emit, queryOptions, truthOptions, modes, modeOf, movableOf, modesUsing, decodeValue, encodeValue, queryBody,
  updateHash, optionOf,
} from "./store.js";
import { $, $$, esc, readable, toast, busy } from "./util.js";

const wid = (name) => "opt-" + name.replace(/[^A-Za-z0-9_-]/g, "-");
const shortTitle = (o) => o.title || readable(o.name.split(".").pop());

/** Is the option a slider? Only when some mode moves it and its range is finite. */
const isSlider = (o) => o.type === "float" && modes().some((m) => m.movable === o.name)
  && Number.isFinite(o.min ?? o.min_exclusive) && Number.isFinite(o.max ?? o.max_exclusive);

function numberAttrs(o) {
  const lo = o.min ?? o.min_exclusive, hi = o.max ?? o.max_exclusive;
  const step = o.step ?? (o.type === "int" ? 1 : "any");
  return `${lo != null ? ` min="${lo}"` : ""}${hi != null ? ` max="${hi}"` : ""} step="${step}"`;
}

function rangeText(o) {
  const parts = [];
  if (o.min != null) parts.push(`≥ ${o.min}`); if (o.min_exclusive != null) parts.push(`> ${o.min_exclusive}`);
  if (o.max != null) parts.push(`≤ ${o.max}`); if (o.max_exclusive != null) parts.push(`< ${o.max_exclusive}`);
  return parts.length ? ` (${parts.join(", ")})` : "";
}

/** One option's widget as HTML: the element carrying data-option holds the value. */
function widgetHtml(o) {
  const id = wid(o.name), tip = esc((o.help || shortTitle(o)) + rangeText(o));
  switch (o.type) {
    case "choice":
      return `<label class="field" title="${tip}"><span>${esc(shortTitle(o))}</span>
        <select id="${id}" data-option="${esc(o.name)}" aria-label="${esc(o.name)}">${(o.choices || []).map((c) =>
          `<option value="${esc(c)}">${esc(c)}</option>`).join("")}</select></label>`;
    case "bool":
      return `<label title="${tip}"><input type="checkbox" id="${id}" data-option="${esc(o.name)}" aria-label="${esc(o.name)}"> ${esc(shortTitle(o))}</label>`;
    case "float":
    case "int":
      if (isSlider(o)) return `<label class="field slider" title="${tip}"><span>${esc(shortTitle(o))}</span>
        <input type="range" id="${id}" data-option="${esc(o.name)}" aria-label="${esc(o.name)}"${numberAttrs(o)}>
        <output for="${id}" data-output="${esc(o.name)}" title="current value"></output></label>`;
      return `<label class="field" title="${tip}"><span>${esc(shortTitle(o))}</span>
        <input type="number" id="${id}" data-option="${esc(o.name)}" aria-label="${esc(o.name)}"${numberAttrs(o)}></label>`;
    case "texts":
      return `<label class="field" title="${tip}; comma-separated${o.max_items ? `, at most ${o.max_items}` : ""}">
        <span>${esc(shortTitle(o))}</span><input type="text" id="${id}" data-option="${esc(o.name)}" aria-label="${esc(o.name)}"></label>`;
    default:
      return `<label class="field" title="${tip}"><span>${esc(shortTitle(o))}</span>
        <input type="text" id="${id}" data-option="${esc(o.name)}" aria-label="${esc(o.name)}"></label>`;
  }
}

/** Options laid out in groups: consecutive checkboxes used by the same modes share a grid. */
function groupsHtml(options) {
  let html = "", checks = null;
  const flush = () => { if (checks) html += `<div class="opts checks" data-modes="${checks.modes}">${checks.html}</div>`; checks = null; };
  for (const o of options) {
    const ms = modesUsing(o.name).join(" ");
    if (o.type === "bool") {
      if (checks && checks.modes !== ms) flush();
      checks = checks || { modes: ms, html: "" };
      checks.html += widgetHtml(o);
      continue;
    }
    flush();
    html += `<div class="opts" data-modes="${ms}">${widgetHtml(o)}</div>`;
  }
  flush();
  return html;
}

const widgetOf = (name) => document.querySelector(`[data-option="${CSS.escape(name)}"]`);

/** Read a widget into UI.values; false (and a toast naming the option) if its text is invalid. */
function readWidget(el) {
  const o = optionOf(el.dataset.option);
  if (!o) return false;
  const r = el.type === "checkbox" ? { value: el.checked } : decodeValue(o, el.value);
  el.classList.toggle("invalid", !!r.error);
  if (r.error) { toast(r.error); return false; }
  UI.values[o.name] = r.value;
  return true;
}

/** Show UI.values in the widgets (after a link, a follow update or a reset). */
export function showValues() {
  $("#query-text").value = UI.text;
  if (UI.mode) $("#mode").value = UI.mode;
  for (const el of $$("[data-option]")) {
    const o = optionOf(el.dataset.option), v = UI.values[el.dataset.option];
    if (!o || v === undefined) continue;
    if (el.type === "checkbox") el.checked = !!v;
    else el.value = o.type === "texts" ? (v || []).join(", ") : (o.type === "float" ? encodeValue(o, v) : String(v));
    el.classList.remove("invalid");
    const out = document.querySelector(`[data-output="${CSS.escape(o.name)}"]`);
    if (out) out.textContent = Number(v).toFixed(3);
  }
  showGtMode();
  for (const cb of $$("#gt-labels input")) cb.checked = (UI.values["gt.labels"] || []).includes(cb.value);
  showMode();
}

/** Show the options of the picked mode only, and its help. */
function showMode() {
  const m = modeOf(UI.mode);
  for (const el of $$("#query-options .opts")) el.classList.toggle("hidden", !m || !el.dataset.modes.split(" ").includes(m.name));
  $("#mode-hint").textContent = m ? (m.help || "") : "The server did not send its query schema (/api/schema), so no options are shown.";
}

function showGtMode() {
  const v = UI.values["gt.mode"];
  $$("#gt-mode button").forEach((b) => b.classList.toggle("on", b.dataset.v === v));
  $("#gt-labels-box").classList.toggle("hidden", v !== "labels");
}

/** Build the mode picker, every option widget and the ground-truth controls from the schema. */
export function buildForm() {
  const text = UI.schema && UI.schema.query.text;
  if (text && text.max_length) $("#query-text").maxLength = text.max_length;
  $("#mode").innerHTML = modes().map((m) => `<option value="${esc(m.name)}" title="${esc(m.help || "")}">${esc(m.title || m.name)}</option>`).join("");
  $("#query-options").innerHTML = groupsHtml(queryOptions());
  // ground truth: the mode as buttons, the label picker for its "labels" choice, the rest generic
  const gm = optionOf("gt.mode");
  $("#gt-mode").innerHTML = gm ? (gm.choices || []).map((c) => `<button type="button" data-v="${esc(c)}" title="${esc(gm.help || "")}">${esc(c)}</button>`).join("") : "";
  $("#gt-options").innerHTML = truthOptions().filter((o) => o.name !== "gt.mode" && o.name !== "gt.labels")
    .map((o) => `<div class="check">${widgetHtml(o)}</div>`).join("");
  fillLabelList();
  bind();
  showValues();
}

function fillLabelList() {
  const box = $("#gt-labels"); box.innerHTML = "";
  for (const l of UI.labels.filter((x) => x.query)) {
    const lab = document.createElement("label");
    lab.dataset.name = l.name;
    lab.innerHTML = `<input type="checkbox" value="${esc(l.name)}"><span class="sw" style="background:${l.color}"></span>${esc(l.readable)}`;
    lab.querySelector("input").addEventListener("change", (e) => {
      const set = new Set(UI.values["gt.labels"] || []);
      if (e.target.checked) set.add(l.name); else set.delete(l.name);
      UI.values["gt.labels"] = Array.from(set);
      rerun();
    });
    box.appendChild(lab);
  }
}

/** Re-run the current query after an option changed (nothing before the first query). */
function rerun() { if (UI.lastQuery && UI.lastQuery.query) runQuery(); else updateHash(); }

function bind() {
  $("#query-form").onsubmit = (e) => { e.preventDefault(); UI.text = $("#query-text").value; runQuery(); };
  $("#query-text").oninput = () => { UI.text = $("#query-text").value; };
  $("#mode").onchange = () => { UI.mode = $("#mode").value; showMode(); rerun(); };
  for (const el of $$("[data-option]")) {
    const o = optionOf(el.dataset.option);
    if (el.type === "range") {
      el.addEventListener("input", () => {
        if (!readWidget(el)) return;
        const out = document.querySelector(`[data-output="${CSS.escape(o.name)}"]`);
        if (out) out.textContent = Number(el.value).toFixed(3);
        moveThreshold(o.name, Number(el.value));
      });
    } else {
      el.addEventListener("change", () => { if (readWidget(el)) rerun(); });
    }
  }
  $$("#gt-mode button").forEach((b) => b.addEventListener("click", () => {
    UI.values["gt.mode"] = b.dataset.v; showGtMode();
    if (b.dataset.v !== "labels" || (UI.values["gt.labels"] || []).length) rerun();
  }));
  $("#gt-filter").oninput = (e) => {
    const f = e.target.value.toLowerCase();
    $$("#gt-labels label").forEach((l) => l.classList.toggle("hidden", !readable(l.dataset.name).toLowerCase().includes(f)));
  };
}

// ------------------------------------------------------------------------------------------ running
let queryId = 0;

/** Run the query in the form on this tab's session; the newest run wins when runs overlap. */
export async function runQuery({ text } = {}) {
  if (UI.following) { toast("This tab follows another session (read-only): stop following to query"); return; }
  if (text !== undefined) { UI.text = text; $("#query-text").value = text; }
  const body = queryBody();
  if (!body.text) { toast("Type a query first (e.g. sofa)"); $("#query-text").focus(); return; }
  if (body.gt && body.gt.mode === "labels" && !(body.gt.labels || []).length) {
    toast("Pick at least one ground-truth label, or use auto / none"); return;
  }
  const id = ++queryId;
  busy(true, `querying “${body.text}”…`);
  document.body.dataset.queryState = "running";
  try {
    const colourMark = UI.colourRequests;
    emit("query-sent", { id, text: body.text });  // panels that can ask for their part of the answer ahead of it (the projector)
    const r = await api("POST", "/api/query", body);
    if (id !== queryId) return;
    // a colour request sent while the query ran is newer than the legend in this answer
    emit("result", { result: r, legend: UI.colourRequests === colourMark });
    updateHash();
  } catch (e) {
    if (id === queryId) { toast(e.message); document.body.dataset.queryState = "error"; }
  } finally { if (id === queryId) busy(false); }
}

let thrBusy = false, thrPending = null;

/** Move the current mode's movable option (threshold tau, relevancy cut-off): only the mask is
 * recomputed. One request at a time; while one runs only the latest value waits. */
async function moveThreshold(name, v) {
  const q = UI.lastQuery && UI.lastQuery.query;
  if (UI.following || !q || movableOf(q.mode) !== name) { updateHash(); return; }
  if (thrBusy) { thrPending = v; return; }
  thrBusy = true;
  try {
    const colourMark = UI.colourRequests;
    const r = await api("POST", "/api/query/threshold", { value: v });
    emit("result", { result: r, legend: UI.colourRequests === colourMark, moved: true });
  } catch (e) { toast(e.message); }
  finally {
    thrBusy = false;
    if (thrPending !== null) { const p = thrPending; thrPending = null; moveThreshold(name, p); }
    else { updateHash(); emit("moved"); }
  }
}
