/* Follow mode: this tab shows another session (a presenter) live and read-only.

"Follow…" lists the other open sessions (GET /api/sessions); picking one posts
/api/session/follow. While following, the server answers this session's GET routes with the
presenter's state, its viewer clients show the presenter's scene and camera, and its event stream
carries the presenter's `query` events: on each one the page re-reads the state and redraws.
Every control that would change the session is disabled; "stop" returns to the tab's own session.
*/

import { api, SID } from "./api.js";
import { UI, adoptParams, emit, updateHash } from "./store.js";
import { showValues } from "./query.js";
import { renderCut, showPickers } from "./view.js";
import { renderLegend } from "./legend.js";
import { loadPanels } from "./plots.js";
import { loadClasses } from "./classes.js";
import { $, $$, debounce, esc, toast } from "./util.js";

/** Disable (or re-enable) every control outside the read-only-safe ones (.ro-ok, data-ro-ok). */
function setReadOnly(on) {
  document.body.classList.toggle("following", on);
  for (const el of $$("input, select, button, textarea")) {
    if (el.closest(".ro-ok") || el.hasAttribute("data-ro-ok")) continue;
    if (on) { if (!el.disabled) { el.disabled = true; el.dataset.roDisabled = "1"; } }
    else if (el.dataset.roDisabled) { el.disabled = false; delete el.dataset.roDisabled; }
  }
}

function showBanner() {
  const f = UI.following;
  $("#follow-banner").classList.toggle("hidden", !f);
  $("#follow-label").textContent = f ? f.label || f.id : "";
  $("#follow-btn").textContent = f ? "Following" : "Follow…";
  $("#follow-btn").classList.toggle("on", !!f);
}

let syncing = false, again = false, stopping = false, shownEvents = 0;

/** Show a query summary (GET /api/query, or a `query` event): params, maps, metrics, legend. */
function showSummary(q) {
  adoptParams(q.query, q.query && q.query.gt);
  if (q.main_id && UI.mapsById[q.main_id]) UI.mainId = q.main_id;
  UI.compareId = q.compare_id && UI.mapsById[q.compare_id] ? q.compare_id : null;
  showValues(); showPickers();
  emit("result", { result: q, legend: false, moved: true });  // the charts follow shortly (below)
  renderLegend(q.legend || null);
  updateHash();
  chartsSoon();
}

/** The presenter's charts and per-class table, once a burst of events (a dragged slider) settles. */
const chartsSoon = debounce(() => { loadPanels(); loadClasses(); }, 200);

/** What a summary does not carry (height cut, camera, the presenter's label), read now and then. */
const refreshSession = debounce(async () => {
  try {
    const [sess, list] = await Promise.all([api("GET", "/api/session"),
      UI.following ? api("GET", "/api/sessions").catch(() => null) : null]);
    applySession(sess, list);
    updateHash();
  } catch (e) { /* the next event tries again */ }
}, 300);

function applySession(sess, list) {
  if (UI.following && list) {
    const p = (list.sessions || []).find((s) => s.id === UI.following.id);
    if (p && p.label) UI.following.label = p.label;
    showBanner();
  }
  if (sess.camera) UI.camera = sess.camera;
  if (sess.cut) renderCut(sess.cut);
}

/** Re-read the whole state the server shows this tab (the presenter's while following) and redraw. */
async function syncFromServer() {
  if (syncing) { again = true; return; }
  syncing = true;
  const mark = shownEvents;
  try {
    const [sess, q, list] = await Promise.all([api("GET", "/api/session"), api("GET", "/api/query"),
      UI.following ? api("GET", "/api/sessions").catch(() => null) : null]);
    applySession(sess, list);
    if (mark === shownEvents) showSummary(q);  // else a newer `query` event is already shown
  } catch (e) { toast("Could not read the session: " + e.message); }
  finally {
    syncing = false;
    if (again) { again = false; syncFromServer(); }
  }
}

/** Follow session `id` (read-only); `label` is what the banner shows. */
export async function startFollowing(id, label) {
  if (!id || id === SID) return;
  try { await api("POST", "/api/session/follow", { presenter: id }); }
  catch (e) { toast("Could not follow that session: " + e.message); return; }
  UI.following = { id, label: label || id };
  setReadOnly(true); showBanner();
 
  await syncFromServer();
}

/** Stop following: the tab shows its own session again. */
async function stopFollowing() {
  stopping = true;
  try { await api("POST", "/api/session/follow", { presenter: null }); }
  catch (e) { toast(e.message); return; }
  finally { stopping = false; }
  leave();
  await syncFromServer();
}

function leave() {
  UI.following = null;
  setReadOnly(false); showBanner();
}

/** A `query` event: while following it is the presenter's summary; show it at once. */
export function onQueryEvent(d) {
  if (!UI.following) return;
  if (!d || !d.slots) { syncFromServer(); return; }
  shownEvents += 1;
  showSummary(d);
  refreshSession();
}

/** A `follow` event {following, label}: the server changed what this session follows (the
 * presenter's session ended, or the presenter itself started following someone). Events that
 * only count a session's followers carry no `following` and change nothing here. */
export function onFollowEvent(d) {
  if (!d || !("following" in d)) return;
  const p = d.following || null;
  if (!p && UI.following) {
    if (stopping) return;  // our own "stop": stopFollowing finishes it
    toast("Stopped following: the presenter's session ended"); leave(); syncFromServer();
  } else if (p && (!UI.following || UI.following.id !== p)) {
    UI.following = { id: p, label: d.label || p }; setReadOnly(true); showBanner();
    syncFromServer();
  } else if (p && d.label) { UI.following.label = d.label; showBanner(); }
}

async function openMenu() {
  const menu = $("#follow-menu");
  menu.innerHTML = '<div class="hint">loading sessions…</div>';
  menu.classList.remove("hidden"); $("#follow-btn").setAttribute("aria-expanded", "true");
  let list;
  try { list = (await api("GET", "/api/sessions")).sessions || []; }
  catch (e) { menu.innerHTML = `<div class="hint">${esc(e.message)}</div>`; return; }
  // tabs with an open 3D view first (a closed tab's session lingers until its idle timeout)
  const others = list.filter((s) => s.id !== SID)
    .sort((a, b) => ((b.viewer_clients > 0) - (a.viewer_clients > 0)) || (a.idle_s - b.idle_s));
  let html = others.length ? "" : '<div class="hint">No other open tab to follow.</div>';
  for (const s of others) {
    html += `<button type="button" role="menuitem" data-sid="${esc(s.id)}" title="session ${esc(s.id)}">
      <b>${esc(s.label || s.id)}</b><span class="sub">${s.viewer_clients ? `${s.viewer_clients} open view(s)` : "no open view"} · idle ${Math.round(s.idle_s || 0)} s</span></button>`;
  }
  if (UI.following) html += '<button type="button" role="menuitem" data-stop="1"><b>stop following</b></button>';
  menu.innerHTML = html;
  for (const b of $$("button[data-sid]", menu)) b.addEventListener("click", () => {
    closeMenu(); startFollowing(b.dataset.sid, b.querySelector("b").textContent);
  });
  const stop = $("button[data-stop]", menu);
  if (stop) stop.addEventListener("click", () => { closeMenu(); stopFollowing(); });
}

function closeMenu() { $("#follow-menu").classList.add("hidden"); $("#follow-btn").setAttribute("aria-expanded", "false"); }

export function bindFollow() {
  $("#follow-btn").addEventListener("click", (e) => {
    e.stopPropagation();
    if ($("#follow-menu").classList.contains("hidden")) openMenu(); else closeMenu();
  });
  document.addEventListener("click", (e) => { if (!e.target.closest(".follow-box")) closeMenu(); });
  document.addEventListener("keydown", (e) => { if (e.key === "Escape") closeMenu(); });
  $("#follow-stop").addEventListener("click", stopFollowing);
}
