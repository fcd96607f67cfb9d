/* The map pickers, the encoder badge, the 3D view (this session's viser page), its height cut,
camera presets and look (shading, RGB tint, point size, background). */

import { api, viewerOrigin, viewerSrc } from "./api.js";
import { UI, emit, on, updateHash } from "./store.js";
import { renderLegend, renderPoints } from "./legend.js";
import { $, $$, debounce, esc, fmtInt, toast, busy } from "./util.js";

/** How a height-cut mode is labelled (presentation only; the modes come from the schema). */
const CUT_LOOK = { auto: "hide ceiling", none: "show all", height: "cut at height" };

export function fillPickers(maps) {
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
      g2.appendChild(new Option(t, m.id));
    }
    sel.appendChild(g1); cmp.appendChild(g2);
  }
  sel.value = maps.main_id;
}

export function showPickers() {
  $("#map-select").value = UI.mainId; $("#compare-select").value = UI.compareId || "";
  const ids = [UI.mainId, UI.compareId].filter(Boolean);
  $("#sim-badge").classList.toggle("hidden", !ids.some((id) => UI.mapsById[id] && UI.mapsById[id].simulated));
  $("#n-voxels").textContent = fmtInt(UI.mapsById[UI.mainId] && UI.mapsById[UI.mainId].n_voxels);
}

export function showStatus(s) {
  const b = $("#encoder-badge");
  const encs = Object.entries(s.encoders || {});
  if (!encs.length) { b.textContent = "encoder loading…"; return; }
  const err = encs.find(([, v]) => v === "error");
  if (err) { b.className = "badge error"; b.textContent = "encoder error"; b.title = Object.values(s.encoder_errors || {}).join("\n"); }
  else if (encs.every(([, v]) => v === "ready")) { b.className = "badge ready"; b.textContent = `encoder: ${encs.map(([k]) => k).join(", ")}`; b.title = "Text encoder loaded; queries run immediately"; }
  else { b.className = "badge loading"; b.textContent = `loading ${encs.map(([k]) => k).join(", ")}…`; b.title = "The text encoder loads in the background; the first query waits for it"; }
}

/** Show the picked map(s) on this session; the server re-runs the current query on them. */
export async function setView() {
  busy(true, "loading map…");
  try {
    const r = await api("POST", "/api/view", { main_id: UI.mainId, compare_id: UI.compareId });
    if (r.query) emit("result", { result: r.query, legend: false });
    if (r.legend) renderLegend(r.legend);
    if (r.cut) renderCut(r.cut);
    loadStyle();
    updateHash();
    emit("view", r);
  } catch (e) { toast(e.message); }
  finally { busy(false); }
}

/** viser's own floating control panel ("Connected"): the dashboard adds no controls to it, and
it covered the top right of the view. The viewer page is ours (same origin, proxied). */
const VIEWER_CSS = "[data-floating-window] { display: none !important; }";

function styleViewer() {
  try {
    const doc = $("#viewer").contentDocument;
    if (!doc || !doc.head || doc.getElementById("lsm-viewer-css")) return;
    const st = doc.createElement("style"); st.id = "lsm-viewer-css"; st.textContent = VIEWER_CSS;
    doc.head.appendChild(st);
  } catch (e) { /* not loaded yet */ }
}

/** Load this session's 3D view, with a camera from a link if there is one (from this page's origin, or with
 * ``?viewer=isolated`` from its cross-site loopback twin: api.js viewerOrigin). */
export async function loadViewer(cam) {
  const f = $("#viewer");
  const origin = await viewerOrigin();
  f.dataset.origin = origin || location.origin;
  f.addEventListener("load", styleViewer, { once: true });  // a cross-site view cannot be styled from here
  f.src = viewerSrc(cam, origin);
}

/** Show a style answer in the view options (and the point budget's status line). */
function showStyle(r) {
  $("#shaded").checked = r.shaded; $("#rgb-tint").checked = r.rgb_tint;
  $("#point-size").value = r.point_scale; $("#background").value = r.background || "#ffffff";
  if (r.points) {
    const sel = $("#point-budget"), v = String(r.points.budget);
    if (![...sel.options].some((o) => o.value === v)) sel.add(new Option(fmtInt(r.points.budget), v));
    sel.value = v;
    renderPoints(r.points);
  }
}

/** Change the 3D view's look (any of point_scale, shaded, background, rgb_tint, points) and show it. */
export async function setStyle(body) {
  try {
    const r = await api("POST", "/api/view/style", body);
    showStyle(r);
    if ("rgb_tint" in body && r.legend) renderLegend(r.legend);
  } catch (e) { toast(e.message); }
}

/** The view options and the point status as the server has them (start-up, after a height cut). */
export async function loadStyle() {
  try { showStyle(await api("GET", "/api/view/style")); } catch (e) { /* the next change shows it */ }
}
const setSizeSoon = debounce(() => setStyle({ point_scale: Number($("#point-size").value) }), 150);

export function buildCutModes(cutModes) {
  $("#cut-mode").innerHTML = cutModes.map((m) => `<option value="${esc(m)}">${esc(CUT_LOOK[m] || m)}</option>`).join("");
}

export function renderCut(c) {
  UI.cut = c;
  const z = $("#cut-z");
  if (c.z_min != null) { z.min = c.z_min.toFixed(2); z.max = (c.z_max + 0.05).toFixed(2); }
  if (c.z != null) z.value = c.z;
  $("#cut-mode").value = c.mode;
  const auto = $("#cut-mode option[value=auto]");
  if (auto) {
    auto.disabled = c.auto_z == null;
    auto.textContent = c.auto_z == null ? `${CUT_LOOK.auto} (no ceiling labels)` : CUT_LOOK.auto;
  }
  $("#cut-box").classList.toggle("hidden", c.mode !== "height");
  $("#cut-value").textContent = c.z != null ? `${Number(c.z).toFixed(2)} m` : "–";
}

/** Set the height cut ({mode, z}); without an argument, from the toolbar. */
export async function setCut(body) {
  if (!body) {
    body = { mode: $("#cut-mode").value };
    if (body.mode === "height") body.z = Number($("#cut-z").value);
  }
  try { renderCut(await api("POST", "/api/view/cut", body)); updateHash(); loadStyle(); } catch (e) { toast(e.message); }
}
const setCutSoon = debounce(() => setCut(), 200);

export function bindView() {
  $("#map-select").addEventListener("change", async (e) => {
    UI.mainId = e.target.value;
    if (UI.compareId === UI.mainId) UI.compareId = null;
    showPickers(); await setView();
  });
  $("#compare-select").addEventListener("change", async (e) => {
    const v = e.target.value || null;
    if (v === UI.mainId) { toast("Pick a different map to compare with"); e.target.value = UI.compareId || ""; return; }
    UI.compareId = v; showPickers(); await setView();
  });
  $("#shaded").addEventListener("change", () => setStyle({ shaded: $("#shaded").checked }));
  $("#rgb-tint").addEventListener("change", () => setStyle({ rgb_tint: $("#rgb-tint").checked }));
  $("#point-size").addEventListener("input", setSizeSoon);
  $("#background").addEventListener("change", () => setStyle({ background: $("#background").value }));
  $("#point-budget").addEventListener("change", () => setStyle({ points: Number($("#point-budget").value) }));
  on("result", () => loadStyle());  // a query's matches change what the budget draws: the status line follows
  loadStyle();
  $("#cut-mode").addEventListener("change", () => setCut());
  $("#cut-z").addEventListener("input", () => { $("#cut-value").textContent = `${Number($("#cut-z").value).toFixed(2)} m`; setCutSoon(); });
  $$("[data-cam]").forEach((b) => b.addEventListener("click", async () => {
    try { await api("POST", "/api/camera", { preset: b.dataset.cam }); } catch (e) { toast(e.message); }
  }));
}
