// Placing an object in a finished job's photograph: pick a mesh (built-in sphere, cube,
// cylinder, or an uploaded OBJ), drag it over the photo (it sits on the surface under the
// pointer: the render API's place.on pixel), turn it, size it, colour it. Every change posts
// a render; the newest finished one is shown as soon as it arrives, older ones superseded.

import { api } from "/app/api.js";
import { cube, cylinder, scaledObj, sphere } from "/app/meshes.js";

const $ = (id) => document.getElementById(id);
const MESH = "object.obj";
let job = null;
let view = "";
let at = null; // the object's surface pixel [u, v]
let posted = 0; // sequence number of the last render asked for
let shown = 0; // ... and of the one on screen
let uploadedObj = null;
let debounce = null;

function naturalSize() {
  const img = $("place-image");
  return [img.naturalWidth || 1, img.naturalHeight || 1];
}

function toPixel(event) {
  const rect = $("place-image").getBoundingClientRect();
  const [w, h] = naturalSize();
  const u = ((event.clientX - rect.left) / rect.width) * w;
  const v = ((event.clientY - rect.top) / rect.height) * h;
  return [Math.min(w, Math.max(0, u)), Math.min(h, Math.max(0, v))];
}

function moveMarker(pixel) {
  at = [Math.round(pixel[0] * 100) / 100, Math.round(pixel[1] * 100) / 100];
  const [w, h] = naturalSize();
  const marker = $("place-marker");
  marker.style.left = `${(100 * at[0]) / w}%`;
  marker.style.top = `${(100 * at[1]) / h}%`;
  marker.hidden = false;
  marker.setAttribute("aria-label", `The object, on the surface at pixel ${at[0].toFixed(1)}, ${at[1].toFixed(1)}: drag it, or move it with the arrow keys`);
}

function meshText() {
  const size = Number($("place-size").value) || 0.2;
  const kind = $("place-mesh").value;
  if (kind === "sphere") return sphere(size / 2);
  if (kind === "cube") return cube(size);
  if (kind === "cylinder") return cylinder(size / 2);
  if (!uploadedObj) throw new Error("choose an OBJ file first");
  return scaledObj(uploadedObj, size);
}

/** The placement (the render API's body) for the current controls. */
export function placement() {
  const albedo = ["place-r", "place-g", "place-b"].map((id) => Number($(id).value));
  return {
    view,
    objects: [{
      name: "object",
      mesh: MESH,
      albedo,
      place: { on: { view, pixel: at }, offset_m: 0, yaw_deg: Number($("place-yaw").value) || 0 },
    }],
  };
}

async function showRender(seq, render) {
  const response = await api(`/v1/jobs/${job}/renders/${render.id}/image?format=png`, { raw: true });
  const url = URL.createObjectURL(await response.blob());
  if (seq <= shown) { URL.revokeObjectURL(url); return; } // a newer one is already on screen
  shown = seq;
  const img = $("place-image");
  const old = img.src;
  img.src = url;
  img.dataset.renderId = render.id;
  img.dataset.pixel = JSON.stringify(render.placement.objects[0].place.on.pixel);
  if (old.startsWith("blob:")) URL.revokeObjectURL(old);
  const error = render.figures.error_estimate;
  const seconds = render.run_seconds ?? render.figures.seconds;
  $("place-status").textContent = `Render ${seq}: ${seconds ? seconds.toFixed(1) : "?"} s` +
    (error ? `, Monte Carlo error ±${error.mean_stderr.toExponential(2)} (mean), ±${error.max_stderr.toExponential(2)} (max)` : "") +
    (posted > seq ? ` — ${posted - seq} newer on the way` : "");
}

async function requestRender() {
  if (!job || !at) return;
  const seq = ++posted;
  $("place-error").textContent = "";
  $("place-status").textContent = `Render ${seq} asked for…`;
  try {
    const form = new FormData();
    form.append("placement", JSON.stringify(placement()));
    form.append("meshes", new Blob([meshText()], { type: "text/plain" }), MESH);
    let render = await api(`/v1/jobs/${job}/renders`, { method: "POST", body: form });
    while (render.state === "queued" || render.state === "running") {
      await new Promise((ok) => setTimeout(ok, 300));
      if (seq < shown) return; // superseded while it ran
      render = await api(`/v1/jobs/${job}/renders/${render.id}`);
    }
    if (render.state === "failed") throw new Error(render.error ? render.error.detail : "render failed");
    await showRender(seq, render);
  } catch (err) {
    if (seq === posted) $("place-error").textContent = `Render ${seq}: ${err.toText ? err.toText() : err.message}`;
  }
}

function soon() {
  clearTimeout(debounce);
  debounce = setTimeout(requestRender, 250);
}

/** Open the panel for job `jobId`, seeing view `viewName`, on image `src` (a URL). */
export function openPlacement(jobId, viewName, src) {
  job = jobId;
  view = viewName;
  posted = shown = 0;
  $("place-section").hidden = false;
  $("place-marker").hidden = true;
  at = null;
  const img = $("place-image");
  img.onload = () => { // the object starts at the photo's centre, reachable from the keyboard
    img.onload = null;
    if (!at) moveMarker([img.naturalWidth / 2, img.naturalHeight / 2]);
  };
  img.src = src;
  $("place-status").textContent = "Drag the object onto a surface of the photo (or click one).";
}

export function wirePlacement() {
  const stage = $("place-stage");
  let dragging = false;
  stage.addEventListener("pointerdown", (e) => {
    if (!job) return;
    e.preventDefault();
    dragging = true;
    stage.setPointerCapture(e.pointerId);
    moveMarker(toPixel(e));
  });
  stage.addEventListener("pointermove", (e) => { if (dragging) moveMarker(toPixel(e)); });
  stage.addEventListener("pointerup", (e) => {
    if (!dragging) return;
    dragging = false;
    moveMarker(toPixel(e));
    requestRender();
  });
  $("place-marker").addEventListener("keydown", (e) => {
    const step = e.shiftKey ? 10 : 1;
    const moves = { ArrowLeft: [-step, 0], ArrowRight: [step, 0], ArrowUp: [0, -step], ArrowDown: [0, step] };
    if (e.key === "Enter" && at) { e.preventDefault(); requestRender(); return; }
    if (!moves[e.key] || !at) return;
    e.preventDefault();
    moveMarker([at[0] + moves[e.key][0], at[1] + moves[e.key][1]]);
    soon();
  });
  for (const id of ["place-mesh", "place-size", "place-yaw", "place-r", "place-g", "place-b"]) {
    $(id).addEventListener("change", soon);
  }
  $("place-obj").addEventListener("change", async (e) => {
    const file = e.target.files[0];
    if (!file) return;
    uploadedObj = await file.text();
    $("place-mesh").value = "upload";
    soon();
  });
}
