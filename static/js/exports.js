/* Exports of this session (3D view PNG, voxels PLY, metrics CSV/JSON) and the share link. */

import { api, fetchFile } from "./api.js";
import { UI, updateHash } from "./store.js";
import { $, $$, toast, busy } from "./util.js";

const FILES = { png: "view.png", ply: "voxels.ply", csv: "metrics.csv", json: "metrics.json" };

/** Download one export of this tab's session (the server renders this tab's view and numbers). */
async function doExport(kind) {
  let url = `/api/export/${FILES[kind]}`;
  if (kind === "png") {  // the view's size times 1, 2 or 4, drawn on the server through this tab's camera
    const f = $("#viewer");
    url += `?width=${Math.max(64, Math.min(4096, f.clientWidth))}&height=${Math.max(64, Math.min(4096, f.clientHeight))}`
      + `&scale=${$("#png-scale").value}&transparent=${$("#png-transparent").checked}`;
  }
  busy(true, `exporting ${kind.toUpperCase()}…`);
  try {
    const r = await fetchFile(url);
    const blob = await r.blob();
    const m = (r.headers.get("content-disposition") || "").match(/filename="([^"]+)"/);
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob); a.download = m ? m[1] : FILES[kind];
    document.body.appendChild(a); a.click(); a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 5000);
  } catch (e) { toast("Export failed: " + e.message); }
  finally { busy(false); }
}

/** Copy a link that restores this tab (with the camera the viewer reports now). */
async function copyLink() {
  try { const c = await api("GET", "/api/camera"); if (c) UI.camera = c; } catch (e) { /* keep the last one */ }
  updateHash();
  const url = location.href;
  try { await navigator.clipboard.writeText(url); toast("Link copied: it restores the map, query, options and camera", true); }
  catch (e) { window.prompt("Copy this link:", url); }
}

export function bindExports() {
  $$("[data-export]").forEach((b) => b.addEventListener("click", () => doExport(b.dataset.export)));
  $("#share-btn").addEventListener("click", copyLink);
}
