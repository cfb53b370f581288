// The annotation panel: picks the photo to show for a view of the picked folder, drives the
// Annotator from the tool buttons, lists the annotations with their errors, and returns the
// manifest the upload sends.

import { Annotator } from "/app/annotate.js";

const $ = (id) => document.getElementById(id);
const SHOWABLE = /\.(png|jpe?g|webp|gif|bmp)$/i;
const KIND_NAMES = { line: "shadow line", plane: "shadow plane", polygon: "known reflectance", scale: "scale" };

let annotator = null;
let manifest = null;
let filesByPath = new Map();

/** The photo a browser can show for a view: its middle LDR bracket (HDR files it can't). */
export function showablePhoto(view) {
  const brackets = (view.exposures || []).map((e) => e.file).filter((f) => SHOWABLE.test(f));
  if (brackets.length) return brackets[Math.floor(brackets.length / 2)];
  return SHOWABLE.test(view.hdr || "") ? view.hdr : null;
}

function describe(it) {
  const fmt = (p) => `(${p[0].toFixed(2)}, ${p[1].toFixed(2)})`;
  if (it.kind === "line") return `shadow ${fmt(it.points[0])} cast by ${fmt(it.points[1])}`;
  if (it.kind === "plane") return `shadow edge ${fmt(it.points[0])}–${fmt(it.points[1])} cast by ${fmt(it.points[2])}–${fmt(it.points[3])}`;
  if (it.kind === "polygon") return `${it.points.length} corners, RGB ${it.rgb.join(", ")}`;
  return `${it.distance_m} m between ${fmt(it.points[0])} and ${fmt(it.points[1])}`;
}

function refresh() {
  $("annotate-step").textContent = annotator.instruction();
  $("annotate-zoom").textContent = `zoom ${annotator.zoom.toFixed(2)}×`;
  const list = $("annotations");
  list.replaceChildren();
  annotator.items.forEach((it, i) => {
    const li = document.createElement("li");
    li.dataset.kind = it.kind;
    li.className = it.error ? "bad" : "";
    const r = annotator.residual(it);
    li.append(`${KIND_NAMES[it.kind]}: ${describe(it)}` + (r === null ? "" : ` — residual ${(r * 1000).toFixed(1)} mm`));
    const remove = document.createElement("button");
    remove.type = "button";
    remove.textContent = "Remove";
    remove.setAttribute("aria-label", `Remove annotation ${i + 1}`);
    remove.addEventListener("click", () => annotator.remove(i));
    li.append(remove);
    if (it.error) {
      const err = document.createElement("span");
      err.className = "error";
      err.textContent = it.error;
      li.append(err);
    }
    list.append(li);
  });
}

async function showView(name) {
  const view = manifest.views.find((v) => v.name === name);
  const path = view && showablePhoto(view);
  const file = path && filesByPath.get(path);
  if (!file) {
    $("annotate-photo").textContent = `view ${name}: no PNG/JPEG photo to show (HDR only)`;
    return;
  }
  const image = new Image();
  image.src = URL.createObjectURL(file);
  await image.decode();
  $("annotate-photo").textContent = `${path}, ${image.naturalWidth}×${image.naturalHeight} px`;
  annotator.load(image, name);
  refresh();
}

/** Open the panel for a picked folder's manifest and files ([{path, file}]). */
export async function openAnnotation(parsedManifest, files) {
  manifest = parsedManifest;
  $("annotate-error").textContent = "";
  filesByPath = new Map(files.map((it) => [it.path, it.file]));
  const section = $("annotate-section");
  section.hidden = false;
  if (!annotator) {
    annotator = new Annotator($("photo"), refresh);
    annotator.scaleDistance = () => Number($("scale-m").value) || 1;
    annotator.onEnter = close;
    for (const radio of document.querySelectorAll("input[name=tool]")) {
      radio.addEventListener("change", () => annotator.setTool(radio.value));
    }
    $("zoom-in").addEventListener("click", () => { annotator.zoomBy(1.25); refresh(); });
    $("zoom-out").addEventListener("click", () => { annotator.zoomBy(0.8); refresh(); });
    $("zoom-fit").addEventListener("click", () => { annotator.fit(); refresh(); });
    $("polygon-close").addEventListener("click", close);
    $("annotate-view").addEventListener("change", (e) => showView(e.target.value));
    $("photo").addEventListener("pointermove", (e) => {
      const [u, v] = annotator.toPhoto(e.offsetX, e.offsetY);
      $("annotate-pointer").textContent = `u ${u.toFixed(2)}, v ${v.toFixed(2)}`;
    });
    $("photo").addEventListener("wheel", () => refresh());
    window.addEventListener("resize", () => annotator.resize());
  }
  const select = $("annotate-view");
  select.replaceChildren(...manifest.views.map((v) => new Option(v.name, v.name)));
  await showView(manifest.views[0].name);
}

function close() {
  const rgb = ["rgb-r", "rgb-g", "rgb-b"].map((id) => Number($(id).value));
  annotator.closePolygon(rgb);
}

/** The manifest to upload: the folder's, with the annotations in place. */
export function annotatedManifest() {
  return annotator && manifest ? annotator.apply(manifest) : manifest;
}

/** Show the API's problems at the annotations they concern; returns the others. */
export function showProblems(problems) {
  if (!annotator) return problems;
  const rest = annotator.attachProblems(problems);
  const general = rest.filter((p) => /^(light|known_reflectance|scale)\b/.test(p.where));
  $("annotate-error").textContent = general.map((p) => `${p.where}: ${p.message}`).join("\n");
  return rest.filter((p) => !general.includes(p));
}

/** A stage's failure that concerns the annotations (the light's fit), shown at them. */
export function showStageError(stage) {
  if (annotator && stage.name === "light_position" && stage.status === "failed") {
    $("annotate-error").textContent = `light_position: ${stage.error}`;
  }
}

/** Show the fitted light (its pixel in the annotated view) and each constraint's residual. */
export function showFit(lightPixel, residuals) {
  if (!annotator || !annotator.image) return;
  annotator.fitted = { light: lightPixel, residuals: residuals || {} };
  annotator.draw();
  refresh();
}

/** The view being annotated ("" when none). */
export function annotatedView() {
  return annotator && annotator.image ? annotator.view : "";
}

/** The annotator (for the page's tests and the results view). */
export function currentAnnotator() {
  return annotator;
}
