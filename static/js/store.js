/* The tab's state, the query schema it is built from, and the share link.

Every list of modes and options comes from GET /api/schema (backend.query.query_schema() on the
server): the page holds no copy. Option values live in `UI.values` under their schema names
("threshold", "postprocess.closing", "gt.mode", ...), typed as the schema says; the query body,
the widgets and the link are all derived from them.

The link (URL hash, URLSearchParams): map, cmp, q, mode, every query option under its schema
name when it differs from its default, gt / gtl / void (ground truth), col (colour mode), hcut
(height cut: auto | none | metres), cam (9 numbers), follow (a presenter's session id).
*/

export const UI = {
  schema: null,               // GET /api/schema: {query: {default_mode, modes, options, truth}, colour_modes, cut_modes}
  mapsById: {}, labels: [],
  mainId: null, compareId: null,
  text: "", mode: null, values: {},
  colourBy: "match",          // the colour mode the server last reported
  colourRequests: 0,          // /api/colour requests issued (a query's legend older than the last one is stale)
  cut: null,                  // the server's CutState
  camera: null,
  lastQuery: null,            // the last QueryResponse shown
  following: null,            // {id, label} of the presenter while this tab follows one
};

// ------------------------------------------------------------------------------------------ events between panels
const listeners = {};
/** Subscribe to a page event ("result", "legend", "follow", ...). */
export function on(kind, fn) { (listeners[kind] = listeners[kind] || []).push(fn); }
export function emit(kind, data) { for (const fn of listeners[kind] || []) fn(data); }

// ------------------------------------------------------------------------------------------ the schema
/** The query options (and ground-truth options) of the schema; [] until it is loaded. */
export const queryOptions = () => (UI.schema ? UI.schema.query.options : []);
export const truthOptions = () => (UI.schema ? UI.schema.query.truth || [] : []);
export const modes = () => (UI.schema ? UI.schema.query.modes : []);
export const modeOf = (name) => modes().find((m) => m.name === name) || null;
export const optionOf = (name) => [...queryOptions(), ...truthOptions()].find((o) => o.name === name) || null;
/** The option a mode's slider moves without re-running the query (null if none). */
export const movableOf = (mode) => { const m = modeOf(mode); return m && m.movable ? m.movable : null; };
/** Modes that list an option (an option no mode lists is shown nowhere). */
export const modesUsing = (name) => modes().filter((m) => (m.options || []).includes(name)).map((m) => m.name);

const clone = (v) => (Array.isArray(v) ? v.slice() : v);

/** Every option at its schema default, and the default mode. */
export function resetToDefaults() {
  UI.values = {};
  for (const o of [...queryOptions(), ...truthOptions()]) UI.values[o.name] = clone(o.default);
  UI.mode = UI.schema ? UI.schema.query.default_mode : null;
  UI.text = "";
}

/** The value of a dotted name inside a nested dict ("postprocess.closing" -> d.postprocess.closing). */
function getPath(d, name) {
  let v = d;
  for (const k of name.split(".")) { if (v == null || typeof v !== "object") return undefined; v = v[k]; }
  return v;
}
function setPath(d, name, value) {
  const ks = name.split("."); let o = d;
  for (const k of ks.slice(0, -1)) o = (o[k] = o[k] && typeof o[k] === "object" ? o[k] : {});
  o[ks[ks.length - 1]] = value;
}

/** The body of POST /api/query: QueryParams.to_dict() keys (nested by the dots) plus "gt". */
export function queryBody() {
  const body = { text: UI.text.trim() };
  if (UI.mode) body.mode = UI.mode;
  for (const [name, v] of Object.entries(UI.values)) setPath(body, name, clone(v));
  return body;
}

/** Take a server's QueryParams dict (and TruthParams dict) into UI: a follower shows its presenter's. */
export function adoptParams(query, gt) {
  if (query) {
    if (typeof query.text === "string") UI.text = query.text;
    if (query.mode && modeOf(query.mode)) UI.mode = query.mode;
    for (const o of queryOptions()) { const v = getPath(query, o.name); if (v !== undefined && v !== null) UI.values[o.name] = clone(v); }
  }
  const g = gt || (query && query.gt);
  if (g) for (const o of truthOptions()) { const v = getPath({ gt: g }, o.name); if (v !== undefined && v !== null) UI.values[o.name] = clone(v); }
}

// ------------------------------------------------------------------------------------------ typed values <-> text
/** An option value as link text. */
export function encodeValue(o, v) {
  if (o.type === "bool") return v ? "1" : "0";
  if (o.type === "texts") return (v || []).join(",");
  if (o.type === "float") return String(Number(Number(v).toFixed(6)));
  return String(v);
}

/** Parse link or widget text into an option value: {value} or {error} (a message naming the option). */
export function decodeValue(o, s) {
  const bad = (why) => ({ error: `${o.name}: ${why}` });
  s = String(s).trim();
  switch (o.type) {
    case "bool":
      if (["1", "true", "on", "yes"].includes(s.toLowerCase())) return { value: true };
      if (["0", "false", "off", "no"].includes(s.toLowerCase())) return { value: false };
      return bad(`expected 1 or 0, got "${s}"`);
    case "choice":
      return (o.choices || []).includes(s) ? { value: s } : bad(`expected one of ${(o.choices || []).join(", ")}, got "${s}"`);
    case "texts": {
      const v = s.split(",").map((x) => x.trim()).filter(Boolean);
      if (o.max_items != null && v.length > o.max_items) return bad(`at most ${o.max_items} items`);
      if (o.min_items != null && v.length < o.min_items) return bad(`at least ${o.min_items} item(s)`);
      return { value: v };
    }
    case "float":
    case "int": {
      const v = Number(s);
      if (s === "" || !Number.isFinite(v)) return bad(`expected a number, got "${s}"`);
      if (o.type === "int" && !Number.isInteger(v)) return bad(`expected a whole number, got "${s}"`);
      if (o.min != null && v < o.min) return bad(`must be >= ${o.min}`);
      if (o.max != null && v > o.max) return bad(`must be <= ${o.max}`);
      if (o.min_exclusive != null && v <= o.min_exclusive) return bad(`must be > ${o.min_exclusive}`);
      if (o.max_exclusive != null && v >= o.max_exclusive) return bad(`must be < ${o.max_exclusive}`);
      return { value: v };
    }
    default:
      return { value: s };
  }
}

const same = (a, b) => JSON.stringify(a) === JSON.stringify(b);

// ------------------------------------------------------------------------------------------ the share link
/** Link keys of the ground-truth options (fixed by the API contract; the rest use schema names). */
const TRUTH_KEYS = { "gt.mode": "gt", "gt.labels": "gtl", "gt.include_void": "void" };
const linkKey = (name) => TRUTH_KEYS[name] || name;

function camToString(c) {
  return [...c.position, ...c.look_at, ...c.up].map((v) => Number(Number(v).toFixed(3))).join(",");
}
function camFromString(s) {
  const v = String(s).split(",").map(Number);
  if (v.length !== 9 || v.some((x) => !Number.isFinite(x))) return null;
  return { position: v.slice(0, 3), look_at: v.slice(3, 6), up: v.slice(6, 9) };
}

/** The tab's state as link text (URLSearchParams). */
export function linkString() {
  const p = new URLSearchParams();
  if (UI.mainId) p.set("map", UI.mainId);
  if (UI.compareId) p.set("cmp", UI.compareId);
  if (UI.text.trim()) p.set("q", UI.text.trim());
  if (UI.mode) p.set("mode", UI.mode);
  for (const o of [...queryOptions(), ...truthOptions()]) {
    const v = UI.values[o.name];
    if (v === undefined || same(v, o.default)) continue;
    p.set(linkKey(o.name), encodeValue(o, v));
  }
  p.set("col", UI.colourBy);
  if (UI.cut && UI.cut.mode !== "auto") p.set("hcut", UI.cut.mode === "height" ? Number(UI.cut.z).toFixed(2) : "none");
  if (UI.camera) p.set("cam", camToString(UI.camera));
  if (UI.following) p.set("follow", UI.following.id);
  return p.toString();
}

/** Keep the URL hash in step with the state, so a reload restores the tab. */
export function updateHash() { history.replaceState(null, "", "#" + linkString()); }

/** Read a link: {map, cmp, q, mode, values, col, hcut, cam, follow, errors}. Option values are
 * checked against the schema; a bad one is left out and named in `errors`. */
/** The camera of a link (null without one): read before the schema arrives, so the 3D view can start loading at once. */
export function linkCamera(hash) {
  const p = new URLSearchParams(String(hash).replace(/^#/, ""));
  return p.has("cam") ? camFromString(p.get("cam")) : null;
}

export function parseLink(hash) {
  const p = new URLSearchParams(String(hash).replace(/^#/, ""));
  const out = { values: {}, errors: [] };
  for (const k of ["map", "cmp", "q", "col", "follow"]) if (p.has(k)) out[k] = p.get(k);
  if (p.has("mode")) {
    if (modeOf(p.get("mode"))) out.mode = p.get("mode");
    else out.errors.push(`mode: no mode "${p.get("mode")}"`);
  }
  for (const o of [...queryOptions(), ...truthOptions()]) {
    const k = linkKey(o.name);
    if (!p.has(k)) continue;
    const r = decodeValue(o, p.get(k));
    if (r.error) out.errors.push(r.error); else out.values[o.name] = r.value;
  }
  if (p.has("hcut")) {
    const h = p.get("hcut");
    if (h === "auto" || h === "none") out.hcut = { mode: h };
    else if (Number.isFinite(Number(h)) && h.trim() !== "") out.hcut = { mode: "height", z: Number(h) };
    else out.errors.push(`hcut: expected auto, none or a height in metres, got "${h}"`);
  }
  if (p.has("cam")) {
    out.cam = camFromString(p.get("cam"));
    if (!out.cam) out.errors.push("cam: expected 9 numbers");
  }
  return out;
}
