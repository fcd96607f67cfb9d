/* Small DOM and formatting helpers shared by every panel module (no state here). */

export const $ = (sel, root = document) => root.querySelector(sel);
export const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

export const fmt = (v, d = 3) => (v === null || v === undefined || Number.isNaN(v)) ? "–" : Number(v).toFixed(d);
export const fmtInt = (v) => (v === null || v === undefined) ? "–" : Number(v).toLocaleString("en-US");
export const esc = (s) => String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
export const readable = (name) => String(name).replace(/_/g, " ");

/** A palette colour (app.css custom property, e.g. "match" -> --match). */
export const colour = (name) => getComputedStyle(document.documentElement).getPropertyValue("--" + name).trim();

/** Take the server's palette ({match: "#ff7f0e", non_match: ..., tp: ...}) into the page's colours. */
export function usePalette(palette) {
  for (const [k, v] of Object.entries(palette || {})) document.documentElement.style.setProperty("--" + k.replace(/_/g, "-"), v);
}

let plotlyLoading = null;
/** plotly.js, run once: when a chart first needs it, or when boot.js asks after the 3D view has started
 * (parsing its 3.5 MB on the main thread the same-origin 3D view shares delayed the view's first picture).
 * Resolves to window.Plotly. */
export function plotly() {
  if (window.Plotly) return Promise.resolve(window.Plotly);
  if (!plotlyLoading) {
    plotlyLoading = new Promise((resolve, reject) => {
      const s = document.createElement("script");
      s.src = "/vendor/plotly.min.js"; s.async = true;
      s.onload = () => resolve(window.Plotly);
      s.onerror = () => { plotlyLoading = null; reject(new Error("could not load plotly.js")); };
      document.head.appendChild(s);
    });
  }
  return plotlyLoading;
}

export function debounce(fn, ms) {
  let t;
  return (...a) => { clearTimeout(t); t = setTimeout(() => fn(...a), ms); };
}

let toastTimer = null;
/** A message in the corner: errors stay 7 s, confirmations (ok) 2.5 s. */
export function toast(msg, ok = false) {
  const t = $("#toast");
  t.textContent = msg; t.classList.toggle("ok", ok); t.classList.remove("hidden");
  clearTimeout(toastTimer); toastTimer = setTimeout(() => t.classList.add("hidden"), ok ? 2500 : 7000);
}

/** The spinner over the 3D view while the server works. */
export function busy(on, text = "working…") {
  $("#busy").classList.toggle("hidden", !on);
  $("#busy-text").textContent = text;
}
