/* LSM Inspector page: talks to the server only through the JSON API (no build step, no CDN). */
"use strict";

const $ = (sel, root = document) => root.querySelector(sel);
const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

const UI = {
  maps: [], labels: [], mapsById: {},
  mainId: null, compareId: null,
  gtMode: "auto", gtLabels: new Set(),
  colourBy: "match",
  lastQuery: null,       // last QueryResponse
  classes: null, classSort: { key: "f1", asc: false },
  camera: null, restoring: false,
  thrBusy: false, thrPending: null,
  evalTimer: null, classesTimer: null,
  queryId: 0,
};

const PLOT_CFG = { displaylogo: false, responsive: true, modeBarButtonsToRemove: ["lasso2d", "select2d", "toImage"] };
const FONT = { family: getComputedStyle(document.documentElement).getPropertyValue("--font"), size: 11, color: "#1f2933" };
const ORANGE = "#ff7f0e", BLUE = "#1f77b4";

// ------------------------------------------------------------------------------------------ helpers
async function api(method, path, body) {
  const opt = { method, headers: {} };
  if (body !== undefined) { opt.headers["Content-Type"] = "application/json"; opt.body = JSON.stringify(body); }
  const r = await fetch(path, opt);
  const ct = r.headers.get("content-type") || "";
  const data = ct.includes("json") ? await r.json() : await r.text();
  if (!r.ok) {
    const msg = (data && data.error) ? data.error : `${r.status} ${r.statusText}`;
    const err = new Error(msg); err.status = r.status; err.field = data && data.field; throw err;
  }
  return data;
}
function toast(msg, ok = false) {
  const t = $("#toast"); t.textContent = msg; t.classList.toggle("ok", ok); t.classList.remove("hidden");
  clearTimeout(toast._t); toast._t = setTimeout(() => t.classList.add("hidden"), ok ? 2500 : 7000);
}
function busy(on, text = "working…") { $("#busy").classList.toggle("hidden", !on); $("#busy-text").textContent = text; }
const fmt = (v, d = 3) => (v === null || v === undefined || Number.isNaN(v)) ? "–" : Number(v).toFixed(d);
const fmtInt = (v) => (v === null || v === undefined) ? "–" : Number(v).toLocaleString("en-US");
const esc = (s) => String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
const readable = (name) => name.replace(/_/g, " ");
function debounce(fn, ms) { let t; return (...a) => { clearTimeout(t); t = setTimeout(() => fn(...a), ms); }; }

// ------------------------------------------------------------------------------------------ start-up
async function init() {
  try {
    const [labels, maps, status] = await Promise.all([api("GET", "/api/labels"), api("GET", "/api/maps"), api("GET", "/api/status")]);
    UI.labels = labels.labels;
    UI.maps = maps.maps; UI.maps.forEach((m) => (UI.mapsById[m.id] = m));
    fillPickers(maps);
    fillLabelList();
    showStatus(status);
    if (maps.errors && maps.errors.length) toast("Some files could not be read: " + maps.errors.join("; "));
  } catch (e) { toast("Could not reach the server: " + e.message); return; }
  bindControls();
  const h = parseHash();
  UI.mainId = h.map && UI.mapsById[h.map] ? h.map : $("#map-select").value;
  UI.compareId = h.cmp && UI.mapsById[h.cmp] && h.cmp !== UI.mainId ? h.cmp : null;
  applyHashToControls(h);
  $("#map-select").value = UI.mainId; $("#compare-select").value = UI.compareId || "";
  updateMapBadges();
  openEvents();
  await setView(false);
  loadViewer(h.cam);
  if (h.cam) { try { await api("POST", "/api/camera", camFromHash(h.cam)); } catch (e) { /* viewer not up yet */ } }
  if (h.col) await setColour(h.col, false);
  if (h.cut) { $("#cut-mode").value = h.cut === "none" ? "none" : "height"; if (h.cut !== "none") $("#cut-z").value = h.cut; await setCut(); }
  if (h.q) await runQuery();
  refreshEval();
}

function loadViewer(cam) {
  let src = "/viewer/?hideViserLogo";
  if (cam) {
    const c = camFromHash(cam);
    if (c) src += `&initialCameraPosition=${c.position.join(",")}&initialCameraLookAt=${c.look_at.join(",")}&initialCameraUp=${c.up.join(",")}`;
  }
  $("#viewer").src = src;
}

function fillPickers(maps) {
  const sel = $("#map-select"), cmp = $("#compare-select");
  sel.innerHTML = ""; cmp.innerHTML = '<option value="">none</option>';
  const groups = {};
  for (const m of maps.maps) (groups[m.scene] = groups[m.scene] || []).push(m);
  for (const [scene, list] of Object.entries(groups)) {
    const g1 = document.createElement("optgroup"); g1.label = scene;
    const g2 = document.createElement("optgroup"); g2.label = scene;
    for (const m of list) {
      const t = `${m.scene} / ${m.method} / ${m.encoder} / ${m.cell_size} m / ${fmtInt(m.n_voxels)} voxels${m.simulated ? " (sim)" : ""}`;
      const o = new Option(t, m.id); o.title = `${m.path}\n${m.dim}-d ${m.dtype} features`; g1.appendChild(o);
      const o2 = new Option(t, m.id); g2.appendChild(o2);
    }
    sel.appendChild(g1); cmp.appendChild(g2);
  }
  sel.value = maps.main_id;
}

function fillLabelList() {
  const box = $("#gt-labels"); box.innerHTML = "";
  for (const l of UI.labels.filter((x) => x.query)) {
    const lab = document.createElement("label");
    lab.dataset.name = l.name;
    lab.innerHTML = `<input type="checkbox" value="${esc(l.name)}"><span class="sw" style="background:${l.color}"></span>${esc(l.readable)}`;
    lab.querySelector("input").addEventListener("change", (e) => {
      if (e.target.checked) UI.gtLabels.add(l.name); else UI.gtLabels.delete(l.name);
      if (UI.lastQuery) runQuery();
    });
    box.appendChild(lab);
  }
}

function showStatus(s) {
  const b = $("#encoder-badge");
  const encs = Object.entries(s.encoders || {});
  if (!encs.length) { b.textContent = "encoder loading…"; return; }
  const err = encs.find(([, v]) => v === "error");
  if (err) { b.className = "badge error"; b.textContent = `encoder error`; b.title = Object.values(s.encoder_errors).join("\n"); }
  else if (encs.every(([, v]) => v === "ready")) { b.className = "badge ready"; b.textContent = `encoder: ${encs.map(([k]) => k).join(", ")}`; b.title = "Text encoder loaded; queries run immediately"; }
  else { b.className = "badge loading"; b.textContent = `loading ${encs.map(([k]) => k).join(", ")}…`; b.title = "The text encoder loads in the background; the first query waits for it"; }
}

function updateMapBadges() {
  const ids = [UI.mainId, UI.compareId].filter(Boolean);
  const sim = ids.some((id) => UI.mapsById[id] && UI.mapsById[id].simulated);
  $("#sim-badge").classList.toggle("hidden", !sim);
  $("#n-voxels").textContent = fmtInt(UI.mapsById[UI.mainId] && UI.mapsById[UI.mainId].n_voxels);
}

// ------------------------------------------------------------------------------------------ controls
function bindControls() {
  $("#query-form").addEventListener("submit", (e) => { e.preventDefault(); runQuery(); });
  $("#mode").addEventListener("change", () => { updateModeOptions(); if (UI.lastQuery) runQuery(); });
  for (const id of ["templates", "negatives", "pp-where", "pp-closing", "pp-blur", "pp-thr", "pp-dilation", "include-void"])
    $("#" + id).addEventListener("change", () => { if (UI.lastQuery) runQuery(); });
  for (const id of ["rel-negatives", "temperature"])
    $("#" + id).addEventListener("change", () => { if (UI.lastQuery) runQuery(); });
  const thr = $("#threshold");
  thr.addEventListener("input", () => { $("#thr-value").textContent = Number(thr.value).toFixed(3); moveThreshold(Number(thr.value)); });
  $("#map-select").addEventListener("change", async (e) => {
    UI.mainId = e.target.value;
    if (UI.compareId === UI.mainId) { UI.compareId = null; $("#compare-select").value = ""; }
    updateMapBadges(); await setView(true);
  });
  $("#compare-select").addEventListener("change", async (e) => {
    const v = e.target.value || null;
    if (v === UI.mainId) { toast("Pick a different map to compare with"); e.target.value = UI.compareId || ""; return; }
    UI.compareId = v; updateMapBadges(); await setView(true);
  });
  $$("#gt-mode button").forEach((b) => b.addEventListener("click", () => {
    UI.gtMode = b.dataset.v; $$("#gt-mode button").forEach((x) => x.classList.toggle("on", x === b));
    $("#gt-labels-box").classList.toggle("hidden", UI.gtMode !== "labels");
    if (UI.lastQuery && (UI.gtMode !== "labels" || UI.gtLabels.size)) runQuery();
  }));
  $("#gt-filter").addEventListener("input", (e) => {
    const f = e.target.value.toLowerCase();
    $$("#gt-labels label").forEach((l) => l.classList.toggle("hidden", !readable(l.dataset.name).toLowerCase().includes(f)));
  });
  $$("#colour-by button").forEach((b) => b.addEventListener("click", () => setColour(b.dataset.v)));
  $("#score-range").addEventListener("change", () => { $("#fixed-range").classList.toggle("hidden", $("#score-range").value !== "fixed"); setColour("score"); });
  $("#range-lo").addEventListener("change", () => setColour("score"));
  $("#range-hi").addEventListener("change", () => setColour("score"));
  $("#cut-mode").addEventListener("change", () => setCut());
  $("#cut-z").addEventListener("input", () => { $("#cut-value").textContent = `${Number($("#cut-z").value).toFixed(2)} m`; setCutSoon(); });
  $$("[data-cam]").forEach((b) => b.addEventListener("click", async () => {
    try { await api("POST", "/api/camera", { preset: b.dataset.cam }); } catch (e) { toast(e.message); }
  }));
  $$("[data-export]").forEach((b) => b.addEventListener("click", () => doExport(b.dataset.export)));
  $("#share-btn").addEventListener("click", copyLink);
  $$(".plot-tools").forEach((el) => {
    const id = el.dataset.plot;
    for (const f of ["png", "svg"]) {
      const btn = document.createElement("button"); btn.textContent = f.toUpperCase(); btn.title = `Download this chart as ${f.toUpperCase()}`;
      btn.addEventListener("click", () => downloadPlot(id, f)); el.appendChild(btn);
    }
  });
  updateModeOptions();
}

function updateModeOptions() {
  const mode = $("#mode").value;
  $$(".opts").forEach((el) => el.classList.toggle("hidden", !el.dataset.mode.split(" ").includes(mode)));
  const thr = $("#threshold");
  if (mode === "relevancy") {
    $("#thr-name").textContent = "Cut-off"; $("#thr-field").title = "relevancy mode: mask = relevancy >= cut-off (relevancy is in [0, 1])";
    thr.min = 0; thr.max = 1; thr.step = 0.005;
    if (thr.dataset.mode !== "relevancy") thr.value = thr.dataset.cutoff || 0.5;
  } else if (mode === "threshold") {
    $("#thr-name").textContent = "Threshold τ"; $("#thr-field").title = "threshold mode: mask = cosine similarity >= tau";
    thr.min = -0.2; thr.max = 1; thr.step = 0.005;
    if (thr.dataset.mode !== "threshold") thr.value = thr.dataset.tau || 0.25;
  }
  thr.dataset.mode = mode;
  $("#thr-value").textContent = Number(thr.value).toFixed(3);
  const hints = {
    vlmaps: "Mask: cos(f, q) > cos(f, 'other'), then closing → blur → > 0.5 → dilation on the voxel grid.",
    threshold: "Mask: cosine similarity ≥ τ. Drag the slider: only the mask is recomputed.",
    segmentation: "Mask: voxels whose most similar label name is the query (plus the query itself if free text).",
    relevancy: "r = min over negatives of exp(s_q/T) / (exp(s_q/T) + exp(s_n/T)); mask: r ≥ cut-off.",
  };
  $("#mode-hint").textContent = hints[mode];
}

function collectQuery() {
  const mode = $("#mode").value, thr = Number($("#threshold").value);
  const tau = mode === "threshold" ? thr : Number($("#threshold").dataset.tau || 0.25);
  const cutoff = mode === "relevancy" ? thr : Number($("#threshold").dataset.cutoff || 0.5);
  return {
    text: $("#query-text").value.trim(),
    mode, templates: $("#templates").value, threshold: tau, negatives: $("#negatives").value,
    postprocess: { where: $("#pp-where").value, closing: $("#pp-closing").checked, blur: $("#pp-blur").checked,
                   threshold: $("#pp-thr").checked, dilation: $("#pp-dilation").checked },
    relevancy_negatives: $("#rel-negatives").value.split(",").map((s) => s.trim()).filter(Boolean),
    temperature: Number($("#temperature").value), cutoff,
    gt: { mode: UI.gtMode, labels: UI.gtMode === "labels" ? Array.from(UI.gtLabels) : [], include_void: $("#include-void").checked },
  };
}

// ------------------------------------------------------------------------------------------ view / query
async function setView(rerun) {
  busy(true, "loading map…");
  try {
    const r = await api("POST", "/api/view", { main_id: UI.mainId, compare_id: UI.compareId });
    if (r.query) renderQuery(r.query); else if (r.legend) renderLegend(r.legend);
    if (r.cut) renderCut(r.cut);
    if (r.query) { loadPanels(); loadClasses(); }
    updateHash();
    if (rerun) refreshEval();
  } catch (e) { toast(e.message); }
  finally { busy(false); }
}

async function runQuery() {
  const body = collectQuery();
  if (!body.text) { toast("Type a query first (e.g. sofa)"); $("#query-text").focus(); return; }
  if (body.gt.mode === "labels" && !body.gt.labels.length) { toast("Pick at least one ground-truth label, or use auto / none"); return; }
  const id = ++UI.queryId;
  busy(true, `querying “${body.text}”…`);
  document.body.dataset.queryState = "running";
  try {
    const r = await api("POST", "/api/query", body);
    if (id !== UI.queryId) return;
    renderQuery(r);
    updateHash();
    loadPanels(); loadClasses();
  } catch (e) { toast(e.message); document.body.dataset.queryState = "error"; }
  finally { if (id === UI.queryId) busy(false); }
}

async function moveThreshold(v) {
  if (!UI.lastQuery) return;
  const mode = UI.lastQuery.query && UI.lastQuery.query.mode;
  if (mode !== "threshold" && mode !== "relevancy") return;
  if (mode === "threshold") $("#threshold").dataset.tau = v; else $("#threshold").dataset.cutoff = v;
  if (UI.thrBusy) { UI.thrPending = v; return; }   // latest wins
  UI.thrBusy = true;
  try {
    const r = await api("POST", "/api/query/threshold", { value: v });
    renderQuery(r);
  } catch (e) { toast(e.message); }
  finally {
    UI.thrBusy = false;
    if (UI.thrPending !== null) { const p = UI.thrPending; UI.thrPending = null; moveThreshold(p); }
    else { updateHash(); loadPanelsSoon(); }
  }
}
const loadPanelsSoon = debounce(() => loadPanels(), 250);

async function setColour(v, rerender = true) {
  UI.colourBy = v;
  $$("#colour-by button").forEach((b) => b.classList.toggle("on", b.dataset.v === v));
  $("#score-range").classList.toggle("hidden", v !== "score");
  $("#fixed-range").classList.toggle("hidden", v !== "score" || $("#score-range").value !== "fixed");
  const body = { colour_by: v };
  if (v === "score") {
    body.score_range = $("#score-range").value;
    if (body.score_range === "fixed") body.fixed_range = [Number($("#range-lo").value), Number($("#range-hi").value)];
  }
  try { const leg = await api("POST", "/api/colour", body); renderLegend(leg); updateHash(); }
  catch (e) { toast(e.message); }
}

function renderCut(c) {
  UI.cut = c;
  const z = $("#cut-z");
  if (c.z_min != null) { z.min = c.z_min.toFixed(2); z.max = (c.z_max + 0.05).toFixed(2); }
  if (c.z != null) z.value = c.z;
  $("#cut-mode").value = c.mode;
  $("#cut-mode option[value=auto]").disabled = c.auto_z == null;
  $("#cut-mode option[value=auto]").textContent = c.auto_z == null ? "hide ceiling (no ceiling labels)" : "hide ceiling";
  $("#cut-box").classList.toggle("hidden", c.mode !== "height");
  $("#cut-value").textContent = c.z != null ? `${Number(c.z).toFixed(2)} m` : "–";
}
async function setCut() {
  const mode = $("#cut-mode").value;
  const body = { mode };
  if (mode === "height") body.z = Number($("#cut-z").value);
  try { renderCut(await api("POST", "/api/view/cut", body)); updateHash(); } catch (e) { toast(e.message); }
}
const setCutSoon = debounce(setCut, 200);

function renderQuery(r) {
  UI.lastQuery = r;
  document.body.dataset.queryState = "done";
  const main = r.slots[0];
  const q = r.query;
  if (q) {
    if ($("#query-text").value.trim() !== q.text) $("#query-text").value = q.text;
    $("#threshold").dataset.tau = q.threshold; $("#threshold").dataset.cutoff = q.cutoff;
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
  if (r.legend) renderLegend(r.legend);
  $("#gt-note").textContent = main.gt_labels ? `Ground truth: ${main.gt_labels.map(readable).join(", ")}` : (main.gt_note || "");
  $$("#classes-table tbody tr").forEach((tr) => tr.classList.toggle("current", tr.dataset.label === (main.gt_labels || [])[0] && main.gt_labels.length === 1));
}

function renderMetrics(r) {
  const body = $("#metrics-body");
  const q = r.query;
  $("#metrics-sub").textContent = q ? `“${q.text}” · ${q.mode}` : "";
  let html = "";
  for (const s of r.slots) {
    const m = s.metrics;
    if (r.slots.length > 1) html += `<div class="slotname"><span class="sw" style="background:${s === r.slots[0] ? "#374151" : "#9ca3af"}"></span>${esc(s.map.name)}</div>`;
    if (!m) { html += `<p class="hint">${esc(s.gt_note || "no ground truth")} · ${fmtInt(s.n_matches)} matches</p>`; continue; }
    html += `<div class="big4">
      <div class="m" title="Precision = TP / (TP + FP): the share of matched voxels that are correct"><div class="v" data-metric="precision">${fmt(m.precision)}</div><div class="l">precision</div></div>
      <div class="m" title="Recall = TP / (TP + FN): the share of ground-truth voxels that were matched"><div class="v" data-metric="recall">${fmt(m.recall)}</div><div class="l">recall</div></div>
      <div class="m" title="F1 = 2TP / (2TP + FP + FN)"><div class="v" data-metric="f1">${fmt(m.f1)}</div><div class="l">F1</div></div>
      <div class="m" title="IoU = TP / (TP + FP + FN)"><div class="v" data-metric="iou">${fmt(m.iou)}</div><div class="l">IoU</div></div>
    </div>
    <div class="counts">
      <div title="True positives: matched voxels whose ground truth is positive (voxel count)"><span class="sw" style="background:#2ca02c"></span> TP<b>${fmtInt(m.tp)}</b></div>
      <div title="False positives: matched voxels whose ground truth is negative (voxel count)"><span class="sw" style="background:#d62728"></span> FP<b>${fmtInt(m.fp)}</b></div>
      <div title="False negatives: ground-truth voxels not matched (voxel count)"><span class="sw" style="background:#9467bd"></span> FN<b>${fmtInt(m.fn)}</b></div>
      <div title="True negatives: evaluated voxels neither matched nor positive (voxel count; used by no headline metric)"><span class="sw" style="background:#d3d3d3"></span> TN<b>${fmtInt(m.tn)}</b></div>
    </div>
    <div class="gt" title="Void and unlabeled voxels are excluded unless 'include void' is on">GT: ${esc((s.gt_labels || []).map(readable).join(", "))} · ${fmtInt(s.n_matches)} matched voxels</div>`;
  }
  body.innerHTML = html || '<p class="hint">No result.</p>';
}

function renderLegend(leg) {
  const el = $("#legend");
  if (!leg) { el.innerHTML = ""; return; }
  const titles = { match: "Query mask", score: "Similarity", gt: "Ground truth (mpcat40)", rgb: "Voxel colour", confusion: "Against ground truth" };
  const both = UI.compareId && leg.colour_by !== "score" && leg.colour_by !== "rgb" ? " (both maps)" : "";
  let html = `<div class="title">${titles[leg.colour_by] || leg.colour_by}${both}</div>`;
  if (leg.colorbar) {
    const cb = leg.colorbar;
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
  el.innerHTML = html;
  el.dataset.colourBy = leg.colour_by;
}

// ------------------------------------------------------------------------------------------ panels
function emptyPlot(id, text) { const el = $("#" + id); Plotly.purge(el); el.innerHTML = `<div class="empty">${esc(text)}</div>`; }
function baseLayout(extra) {
  return Object.assign({ font: FONT, margin: { l: 46, r: 10, t: 10, b: 38 }, paper_bgcolor: "#fff", plot_bgcolor: "#fff",
    legend: { orientation: "h", y: -0.22, x: 0, font: { size: 10 } }, hoverlabel: { font: { size: 11 } } }, extra || {});
}

async function loadPanels() {
  if (!UI.lastQuery || !window.Plotly) return;
  let p;
  try { p = await api("GET", "/api/panels?slot=0"); } catch (e) { return; }
  // --- PR curve
  if (p.pr && p.pr.precision.length) {
    const pr = p.pr;
    const traces = [{ x: pr.recall, y: pr.precision, mode: "lines", name: `cosine (AP ${fmt(pr.ap)})`, line: { color: BLUE, width: 2, shape: "hv" },
      customdata: pr.thresholds, hovertemplate: "t = %{customdata:.3f}<br>R %{x:.3f} · P %{y:.3f}<extra></extra>" }];
    traces.push({ x: [pr.best_recall], y: [pr.best_precision], mode: "markers", name: `F1-optimal t = ${fmt(pr.best_threshold)} (F1 ${fmt(pr.best_f1)})`,
      marker: { color: "#2ca02c", size: 10, symbol: "star" }, hovertemplate: "F1-optimal threshold %{text}<extra></extra>", text: [fmt(pr.best_threshold)] });
    if (p.otsu_point && p.otsu_point.recall != null) traces.push({ x: [p.otsu_point.recall], y: [p.otsu_point.precision], mode: "markers",
      name: `Otsu t = ${fmt(p.otsu)}`, marker: { color: "#9467bd", size: 9, symbol: "diamond" }, hovertemplate: "Otsu threshold<extra></extra>" });
    if (p.current && p.current.recall != null) traces.push({ x: [p.current.recall], y: [p.current.precision], mode: "markers",
      name: p.current.threshold != null ? `current τ = ${fmt(p.current.threshold)}` : `current ${p.mode} mask`,
      marker: { color: ORANGE, size: 11, line: { color: "#000", width: 1 } }, hovertemplate: "current mask<br>R %{x:.3f} · P %{y:.3f}<extra></extra>" });
    Plotly.react("pr-plot", traces, baseLayout({ xaxis: { title: { text: "recall", standoff: 4 }, range: [0, 1.02] },
      yaxis: { title: { text: "precision", standoff: 4 }, range: [0, 1.02] }, margin: { l: 46, r: 10, t: 6, b: 38 },
      legend: { orientation: "v", x: 0.99, xanchor: "right", y: 0.99, bgcolor: "rgba(255,255,255,.8)", font: { size: 10 } } }), PLOT_CFG);
  } else emptyPlot("pr-plot", "The PR curve needs a ground truth: use a label name as the query or pick labels.");
  // --- histogram
  const h = p.hist, centres = h.edges.slice(0, -1).map((e, i) => (e + h.edges[i + 1]) / 2);
  const width = h.edges[1] - h.edges[0];
  const tr = [];
  if (h.pos) {
    tr.push({ x: centres, y: h.neg, type: "bar", name: "GT−", marker: { color: BLUE }, opacity: 0.65, width, hovertemplate: "cos %{x:.3f}: %{y} GT− voxels<extra></extra>" });
    tr.push({ x: centres, y: h.pos, type: "bar", name: "GT+", marker: { color: ORANGE }, opacity: 0.75, width, hovertemplate: "cos %{x:.3f}: %{y} GT+ voxels<extra></extra>" });
  } else tr.push({ x: centres, y: h.all, type: "bar", name: "all voxels", marker: { color: "#7f7f7f" }, width });
  const shapes = [], ann = [];
  const vline = (x, color, text, dash) => { if (x == null) return; shapes.push({ type: "line", x0: x, x1: x, yref: "paper", y0: 0, y1: 1, line: { color, width: 1.5, dash } }); ann.push({ x, yref: "paper", y: 1, text, showarrow: false, font: { size: 10, color }, xanchor: "left", yanchor: "top" }); };
  if (p.mode === "threshold" && p.current) vline(p.current.threshold, "#000", " τ", "solid");
  if (p.pr) vline(p.pr.best_threshold, "#2ca02c", " F1*", "dash");
  vline(p.otsu, "#9467bd", " Otsu", "dot");
  Plotly.react("hist-plot", tr, baseLayout({ barmode: "overlay", bargap: 0, shapes, annotations: ann,
    xaxis: { title: { text: "cosine similarity to the query", standoff: 4 } }, yaxis: { title: { text: "voxels", standoff: 4 }, type: "log" } }), PLOT_CFG);
}

function downloadPlot(id, format) {
  const el = $("#" + id);
  if (!el || !el.data) { toast("Nothing to download yet"); return; }
  const q = UI.lastQuery && UI.lastQuery.query ? "_" + UI.lastQuery.query.text.replace(/[^A-Za-z0-9]+/g, "-") : "";
  Plotly.downloadImage(el, { format, filename: `${id.replace("-plot", "")}${q}`, width: el.clientWidth * 2 > 600 ? 900 : 600, height: 500 });
}

// ------------------------------------------------------------------------------------------ per-class table
const CLASS_COLS = [
  ["label", "label", "mpcat40 label"], ["n_true", "GT voxels", "voxels whose ground truth is this label"],
  ["n_pred", "matched", "voxels in the query's mask"], ["precision", "P", "precision = TP/(TP+FP)"],
  ["recall", "R", "recall = TP/(TP+FN)"], ["f1", "F1", "2TP/(2TP+FP+FN)"], ["iou", "IoU", "TP/(TP+FP+FN)"],
  ["ap", "AP", "average precision of the cosine score (threshold-free)"], ["best_f1", "F1*", "F1 at the F1-optimal cosine threshold (oracle)"],
  ["best_threshold", "t*", "the F1-optimal cosine threshold"],
];

async function loadClasses() {
  clearTimeout(UI.classesTimer);
  let r;
  try { r = await api("GET", "/api/classes"); } catch (e) { $("#classes-sub").textContent = e.message; return; }
  const prog = $("#classes-progress");
  if (r.status === "running") {
    prog.classList.remove("hidden"); prog.querySelector(".bar").style.width = `${(r.progress * 100).toFixed(0)}%`;
    prog.querySelector(".txt").textContent = `computing ${r.mode} per class · ${r.message}`;
    UI.classesTimer = setTimeout(loadClasses, 700);
    return;
  }
  prog.classList.add("hidden");
  if (r.status === "error") { $("#classes-sub").textContent = r.error; return; }
  if (r.rows) {
    UI.classes = r;
    const valid = r.rows.filter((x) => x.f1 != null);
    const macro = valid.length ? valid.reduce((a, x) => a + x.f1, 0) / valid.length : null;
    $("#classes-sub").textContent = `${UI.mapsById[r.map_id] ? UI.mapsById[r.map_id].name : r.map_id} · ${r.mode} mode · ${r.rows.length} labels · macro F1 ${fmt(macro)}`;
    $("#classes-sub").title = "Macro F1: mean over labels present in the map (methods.md §3.4)";
    renderClasses();
  }
}

function renderClasses() {
  const t = $("#classes-table"); const r = UI.classes; if (!r) return;
  const { key, asc } = UI.classSort;
  t.querySelector("thead").innerHTML = "<tr>" + CLASS_COLS.map(([k, name, tip]) =>
    `<th data-k="${k}" title="${esc(tip)}" class="${k === key ? "sorted" + (asc ? " asc" : "") : ""}">${name}</th>`).join("") + "</tr>";
  $$("th", t).forEach((th) => th.addEventListener("click", () => {
    const k = th.dataset.k; UI.classSort = { key: k, asc: UI.classSort.key === k ? !UI.classSort.asc : k === "label" }; renderClasses();
  }));
  const rows = r.rows.slice().sort((a, b) => {
    const x = a[key], y = b[key];
    if (x == null && y == null) return 0; if (x == null) return 1; if (y == null) return -1;
    const c = typeof x === "string" ? x.localeCompare(y) : x - y; return asc ? c : -c;
  });
  const maxN = Math.max(...rows.map((x) => x.n_true), 1);
  const cur = UI.lastQuery && UI.lastQuery.slots[0].gt_labels;
  t.querySelector("tbody").innerHTML = rows.map((x) => `<tr data-label="${esc(x.label)}" class="${cur && cur.length === 1 && cur[0] === x.label ? "current" : ""}" title="Query “${esc(readable(x.label))}”">
    <td><span class="sw" style="background:${x.color}"></span> ${esc(readable(x.label))}</td>
    <td><span class="bar" style="width:${(40 * x.n_true / maxN).toFixed(1)}px"></span>${fmtInt(x.n_true)}</td><td>${fmtInt(x.n_pred)}</td>
    ${["precision", "recall", "f1", "iou", "ap", "best_f1", "best_threshold"].map((k) => `<td class="${x[k] == null ? "na" : ""}">${fmt(x[k])}</td>`).join("")}</tr>`).join("");
  $$("tbody tr", t).forEach((tr) => tr.addEventListener("click", () => {
    $("#query-text").value = readable(tr.dataset.label);
    if (UI.gtMode !== "auto") $$("#gt-mode button").find((b) => b.dataset.v === "auto").click();
    runQuery();
  }));
}

// ------------------------------------------------------------------------------------------ eval panels
async function refreshEval() {
  clearTimeout(UI.evalTimer);
  let r;
  try { r = await api("GET", "/api/eval"); } catch (e) { $("#eval-sub").textContent = e.message; return; }
  const prog = $("#eval-progress");
  if (r.status === "running") {
    prog.classList.remove("hidden"); prog.querySelector(".bar").style.width = `${(r.progress * 100).toFixed(0)}%`;
    prog.querySelector(".txt").textContent = `lsm eval ${(r.progress * 100).toFixed(0)}% · ${r.message || ""}`;
    $("#eval-sub").textContent = "computing in the background (once; cached beside the maps)";
    for (const id of ["intra-plot", "w2-plot", "box-plot", "res-plot"]) if (!$("#" + id).data) emptyPlot(id, "computing…");
    UI.evalTimer = setTimeout(refreshEval, 1500);
    return;
  }
  prog.classList.add("hidden");
  if (r.status === "error") { $("#eval-sub").textContent = "evaluation failed: " + r.error; for (const id of ["intra-plot", "w2-plot", "box-plot", "res-plot"]) emptyPlot(id, r.error); return; }
  if (r.status !== "done") { $("#eval-sub").textContent = r.message || ""; for (const id of ["intra-plot", "w2-plot", "box-plot", "res-plot"]) emptyPlot(id, r.message || "not available"); return; }
  const mm = UI.mapsById[UI.mainId];
  $("#w2-sub").textContent = mm ? `${mm.method} (${mm.encoder})` : "";
  const ms = (r.summary && r.summary.inter_summary || []).filter((x) => x.ratio != null)
    .map((x) => `${x.method}: median W2² non-matching / matching = ${fmt(x.ratio, 2)}`).join(" · ");
  $("#eval-sub").textContent = (r.source ? `lsm eval result (${r.source})` : "") + (ms ? " · " + ms : "");
  $("#eval-sub").title = r.out_dir ? `lsm eval output: ${r.out_dir}` : "";
  const figs = r.figures || {};
  const place = { intra: "intra-plot", w2: "w2-plot", box: "box-plot", resolution: "res-plot" };
  for (const [k, id] of Object.entries(place)) {
    const f = figs[k];
    if (!f || f.empty) { emptyPlot(id, (f && f.empty) || "not available for this map set"); continue; }
    const el = $("#" + id);
    // drop a "computing…" message; an existing plot must stay for Plotly.react (clearing its DOM
    // under Plotly leaves a blank panel on the next refresh)
    if (!el.data) el.innerHTML = "";
    const layout = Object.assign({}, f.layout || {}, { autosize: true, font: FONT, paper_bgcolor: "#fff", plot_bgcolor: "#fff" });
    layout.margin = { l: 56, r: 14, t: k === "box" ? 40 : 24, b: k === "box" ? 120 : 118 };
    layout.legend = k === "box" ? Object.assign({}, layout.legend || {}, { font: { size: 10 } })
      : { orientation: "h", x: 0, xanchor: "left", y: -0.3, yanchor: "top", font: { size: 9.5 } };
    for (const ax of Object.keys(layout).filter((a) => /^xaxis\d*$/.test(a)))
      if (layout[ax].title) layout[ax].title = Object.assign({}, typeof layout[ax].title === "object" ? layout[ax].title : { text: layout[ax].title }, { standoff: 4, font: { size: 11 } });
    for (const ax of Object.keys(layout).filter((a) => /^[xy]axis\d*$/.test(a)))
      layout[ax] = Object.assign({ gridcolor: "#eef0f3", zerolinecolor: "#d0d4da" }, layout[ax]);
    Plotly.react(id, f.data || [], layout, PLOT_CFG);
  }
}

// ------------------------------------------------------------------------------------------ events from the viewer
function openEvents() {
  const es = new EventSource("/api/events");
  es.addEventListener("pick", (e) => renderPick(JSON.parse(e.data).data));
  es.addEventListener("selection", (e) => renderSelection(JSON.parse(e.data).data));
  es.addEventListener("camera", (e) => { UI.camera = JSON.parse(e.data).data; updateHash(); });
  es.addEventListener("status", (e) => showStatus(JSON.parse(e.data).data));
  es.addEventListener("job", (e) => {
    const j = JSON.parse(e.data).data;
    if (j.name === "eval" && j.status !== "running") refreshEval();
    if (j.name === "classes" && j.status !== "running") loadClasses();
  });
  es.addEventListener("error", () => { /* EventSource reconnects by itself */ });
}

function renderPick(d) {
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

function renderSelection(s) {
  const el = $("#selection-info");
  if (!s) { el.classList.add("hidden"); return; }
  el.classList.remove("hidden");
  let html = `<span><span class="k">box selection</span> <b>${fmtInt(s.n_selected)}</b> voxels</span>`;
  for (const m of s.maps) {
    if (s.maps.length > 1) html += `<span class="k">${esc(m.name)}:</span> <b>${fmtInt(m.n_selected)}</b>`;
    if (m.n_matches != null) html += `<span title="selected voxels in the query mask"><span class="k">matches</span> <b>${fmtInt(m.n_matches)}</b></span>`;
    if (m.metrics && m.metrics.f1 != null) html += `<span title="F1 of the query restricted to the selection"><span class="k">F1 in box</span> <b>${fmt(m.metrics.f1)}</b></span>`;
    html += (m.labels || []).slice(0, 8).map((l) => `<span class="chip" title="${fmtInt(l.count)} voxels"><span class="sw" style="background:${l.color}"></span>${esc(readable(l.label))} <span class="mono">${fmtInt(l.count)}</span></span>`).join("");
  }
  html += ` <button class="btn" id="clear-sel" title="Remove the selection box and the highlight">clear</button>`;
  el.innerHTML = html;
  $("#clear-sel").addEventListener("click", async () => { await api("DELETE", "/api/selection"); el.classList.add("hidden"); });
}

// ------------------------------------------------------------------------------------------ exports, share link
async function doExport(kind) {
  const files = { png: "view.png", ply: "voxels.ply", csv: "metrics.csv", json: "metrics.json" };
  let url = `/api/export/${files[kind]}`;
  if (kind === "png") {
    const f = $("#viewer");
    url += `?width=${Math.max(64, Math.min(4096, f.clientWidth))}&height=${Math.max(64, Math.min(4096, f.clientHeight))}`;
  }
  busy(true, `exporting ${kind.toUpperCase()}…`);
  try {
    const r = await fetch(url);
    if (!r.ok) { const b = await r.json().catch(() => ({})); throw new Error(b.error || r.statusText); }
    const blob = await r.blob();
    const cd = r.headers.get("content-disposition") || "";
    const m = cd.match(/filename="([^"]+)"/);
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob); a.download = m ? m[1] : files[kind];
    document.body.appendChild(a); a.click(); a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 5000);
  } catch (e) { toast("Export failed: " + e.message); }
  finally { busy(false); }
}

function parseHash() {
  const p = new URLSearchParams(location.hash.replace(/^#/, ""));
  const o = {}; for (const [k, v] of p.entries()) o[k] = v; return o;
}
function camFromHash(s) {
  const v = String(s).split(",").map(Number);
  if (v.length !== 9 || v.some((x) => !Number.isFinite(x))) return null;
  return { position: v.slice(0, 3), look_at: v.slice(3, 6), up: v.slice(6, 9) };
}
function applyHashToControls(h) {
  if (h.q) $("#query-text").value = h.q;
  if (h.mode) $("#mode").value = h.mode;
  if (h.tpl) $("#templates").value = h.tpl;
  if (h.neg) $("#negatives").value = h.neg;
  if (h.pp) $("#pp-where").value = h.pp;
  if (h.ppf && /^[01]{4}$/.test(h.ppf)) ["pp-closing", "pp-blur", "pp-thr", "pp-dilation"].forEach((id, i) => ($("#" + id).checked = h.ppf[i] === "1"));
  if (h.tau) $("#threshold").dataset.tau = h.tau;
  if (h.cut) $("#threshold").dataset.cutoff = h.cut;
  if (h.rn) $("#rel-negatives").value = h.rn;
  if (h.T) $("#temperature").value = h.T;
  if (h.iv) $("#include-void").checked = h.iv === "1";
  if (h.gt) {
    UI.gtMode = h.gt; $$("#gt-mode button").forEach((x) => x.classList.toggle("on", x.dataset.v === h.gt));
    $("#gt-labels-box").classList.toggle("hidden", h.gt !== "labels");
  }
  if (h.gtl) for (const n of h.gtl.split(",").filter(Boolean)) { UI.gtLabels.add(n); const cb = $(`#gt-labels input[value="${CSS.escape(n)}"]`); if (cb) cb.checked = true; }
  $("#threshold").dataset.mode = "";
  updateModeOptions();
}
function hashString() {
  const q = collectQuery();
  const p = new URLSearchParams();
  p.set("map", UI.mainId); if (UI.compareId) p.set("cmp", UI.compareId);
  if (q.text) p.set("q", q.text);
  p.set("mode", q.mode); p.set("tpl", q.templates);
  if (q.mode === "vlmaps") { p.set("neg", q.negatives); p.set("pp", q.postprocess.where);
    p.set("ppf", ["closing", "blur", "threshold", "dilation"].map((k) => (q.postprocess[k] ? "1" : "0")).join("")); }
  if (q.mode === "threshold") p.set("tau", q.threshold.toFixed(3));
  if (q.mode === "relevancy") { p.set("cut", q.cutoff.toFixed(3)); p.set("rn", q.relevancy_negatives.join(",")); p.set("T", String(q.temperature)); }
  p.set("gt", q.gt.mode); if (q.gt.mode === "labels") p.set("gtl", q.gt.labels.join(","));
  if (q.gt.include_void) p.set("iv", "1");
  p.set("col", UI.colourBy);
  if (UI.cut && UI.cut.mode !== "auto") p.set("cut", UI.cut.mode === "height" ? Number(UI.cut.z).toFixed(2) : "none");
  if (UI.camera) p.set("cam", [...UI.camera.position, ...UI.camera.look_at, ...UI.camera.up].map((v) => Number(v).toFixed(3)).join(","));
  return p.toString();
}
function updateHash() { history.replaceState(null, "", "#" + hashString()); }
async function copyLink() {
  try { const c = await api("GET", "/api/camera"); if (c) UI.camera = c; } catch (e) { /* keep the last one */ }
  updateHash();
  const url = location.href;
  try { await navigator.clipboard.writeText(url); toast("Link copied: it restores the map, query, options and camera", true); }
  catch (e) { window.prompt("Copy this link:", url); }
}

window.LSM = { UI, runQuery, loadPanels, loadClasses, refreshEval, hashString };
window.addEventListener("DOMContentLoaded", init);
