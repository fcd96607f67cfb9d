/* The page's only way to the server: every /api call carries this tab's session id.

A tab is one server session (contract: docs/dashboard.md, "Sessions"). The id is made fresh on
every page load, so a new tab never inherits another tab's state; what a reload restores comes
from the link in the URL hash (store.js), not from the server.
*/

export const SESSION_HEADER = "X-LSM-Session";

/** A fresh session id: 32 hex digits (crypto.randomUUID without dashes). randomUUID exists only
 * in secure contexts (https, localhost); a dashboard opened over plain http on a LAN address
 * (a demo with followers) falls back to getRandomValues, which every context has. */
function newSessionId() {
  if (crypto.randomUUID) return crypto.randomUUID().replace(/-/g, "");
  return Array.from(crypto.getRandomValues(new Uint8Array(16)), (b) => b.toString(16).padStart(2, "0")).join("");
}

export const SID = newSessionId();

/** A JSON API call; a 4xx/5xx answer throws an Error with the server's message, status and field. */
export async function api(method, path, body) {
  const opt = { method, headers: { [SESSION_HEADER]: SID } };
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

/** A file download from the API (exports): the raw Response, or an Error with the server's message. */
export async function fetchFile(path) {
  const r = await fetch(path, { headers: { [SESSION_HEADER]: SID } });
  if (!r.ok) {
    const b = await r.json().catch(() => ({}));
    const err = new Error(b.error || r.statusText); err.status = r.status; throw err;
  }
  return r;
}

/** This session's server-sent events (EventSource cannot set headers: the id goes in the query).
 * `handlers` maps an event type to fn(data, event); EventSource reconnects by itself. */
export function openEvents(handlers) {
  const es = new EventSource(`/api/events?session=${encodeURIComponent(SID)}`);
  for (const [kind, fn] of Object.entries(handlers)) {
    es.addEventListener(kind, (e) => { const ev = JSON.parse(e.data); fn(ev.data, ev); });
  }
  es.addEventListener("error", () => { /* reconnects by itself */ });
  return es;
}

/** The 3D view of this session: viser's page under /viewer/s/<sid>/ (its websocket is then
 * /viewer/s/<sid>, which the server ties to this session), with an initial camera if given;
 * ``origin`` (e.g. "http://localhost:8000") loads it from another origin of this server. */
export function viewerSrc(cam, origin = "") {
  let src = `${origin}/viewer/s/${SID}/?hideViserLogo`;
  if (cam) src += `&initialCameraPosition=${cam.position.join(",")}&initialCameraLookAt=${cam.look_at.join(",")}`
    + `&initialCameraUp=${cam.up.join(",")}`;
  return src;
}

const LOOPBACK_TWIN = { "localhost": "127.0.0.1", "127.0.0.1": "localhost", "[::1]": "localhost" };

/** The origin to load the 3D view from: "" (this page's) unless the page was opened with ``?viewer=isolated`` on
 * a loopback name, then the other loopback name of the same server (localhost <-> 127.0.0.1): a cross-site
 * iframe, which Chromium's and Firefox's site isolation run in a renderer process of its own, so the software-
 * WebGL frames of the 3D view (about 0.3 s each on the main thread of the process that draws them) no longer
 * hold the page's main thread. Only when that origin answers without this page's cookies (a tiny image, no
 * token needed: a server started with a token needs its cookie, which a cross-site frame does not send), else
 * this page's origin; a page opened via any other host name always loads it from its own origin. */
export async function viewerOrigin(search = location.search, loc = location) {
  if (new URLSearchParams(search).get("viewer") !== "isolated") return "";
  const twin = LOOPBACK_TWIN[loc.hostname];
  if (!twin) return "";
  const origin = `${loc.protocol}//${twin}${loc.port ? ":" + loc.port : ""}`;
  const ok = await new Promise((resolve) => {
    const img = new Image();
    const t = setTimeout(() => resolve(false), 5000);  // a loaded machine answers late; the fallback is slow only when it fails
    img.onload = () => { clearTimeout(t); resolve(true); };
    img.onerror = () => { clearTimeout(t); resolve(false); };
    img.src = `${origin}/static/probe.svg?${Date.now()}`;
  });
  return ok ? origin : "";
}
