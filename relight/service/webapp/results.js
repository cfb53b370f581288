// A finished job's results: the light (position and its uncertainty, the fit's residuals),
// every material with its status, downloads of every artifact; then the placement panel on
// the job's photograph.

import { api } from "/app/api.js";
import { annotatedView, showFit } from "/app/annotate-ui.js";
import { parseColmap, project } from "/app/camera.js";
import { openPlacement } from "/app/place.js";
import { polarPlot } from "/app/polar.js";

const $ = (id) => document.getElementById(id);

async function artifactBlob(jobId, name) {
  const response = await api(`/v1/jobs/${jobId}/artifacts/${name}`, { raw: true });
  return response.blob();
}

async function artifactJson(jobId, name) {
  return JSON.parse(await (await artifactBlob(jobId, name)).text());
}

const fmt = (x, digits = 3) => (typeof x === "number" ? x.toFixed(digits) : "—");

function showLight(light) {
  const std = (light.position_uncertainty || {}).std_m || (light.fit || {}).std_m || [];
  const pos = light.position.map((x, i) => `${fmt(x)} ± ${fmt(std[i], 4)}`).join(", ");
  const fit = light.fit;
  const lines = [`Light at (${pos}) m, world frame.`];
  if (fit) {
    lines.push(`Fit of ${fit.lines} shadow lines and ${fit.planes} planes: rms distance ${fmt(fit.rms_distance_m, 4)} m, condition number ${fmt(fit.condition_number, 1)}.`);
    const res = fit.residuals_m || {};
    (res.lines || []).forEach((r, i) => lines.push(`  shadow line ${i + 1}: residual ${fmt(r, 4)} m`));
    (res.planes || []).forEach((r, i) => lines.push(`  shadow plane ${i + 1}: residual ${fmt(r, 4)} m`));
  }
  if (light.summary) {
    lines.push(`Goniometric: ${light.samples.length} measured directions, fit rms ${fmt(100 * light.summary.goniometric_fit_rms_relative, 2)} %, covering ${fmt(light.summary.covered_solid_angle_sr, 2)} sr.`);
  }
  $("results-light").textContent = lines.join("\n");
}

function showMaterials(materials) {
  const body = $("results-materials").tBodies[0];
  body.replaceChildren();
  const uncertain = materials.uncertain || {};
  for (const [name, rgb] of Object.entries(materials)) {
    if (!Array.isArray(rgb)) continue;
    const row = body.insertRow();
    row.insertCell().textContent = name;
    const swatch = document.createElement("span");
    swatch.className = "swatch";
    swatch.style.background = `rgb(${rgb.map((c) => Math.round(255 * Math.min(1, c) ** (1 / 2.2))).join(",")})`;
    const cell = row.insertCell();
    cell.append(swatch, ` ${rgb.map((c) => fmt(c)).join(", ")}`);
    row.insertCell().textContent = uncertain[name] || "recovered";
    if (uncertain[name]) row.className = "uncertain";
  }
}

function showCheck(errors) {
  const lines = Object.entries(errors).map(([view, e]) =>
    `${view}: re-rendered with the recovered light and materials, relative error ${fmt(100 * e.pixel_relative_error, 1)} % per pixel, ` +
    `${fmt(100 * e.block_relative_error, 1)} % per block (90th percentile ${fmt(100 * e.block_p90, 1)} %), ` +
    `Monte Carlo ±${fmt(100 * e.median_relative_stderr, 1)} %`);
  $("results-check").textContent = lines.join("\n");
}

function showDownloads(jobId, listing) {
  const main = $("results-downloads");
  const more = $("results-downloads-more");
  main.replaceChildren();
  more.replaceChildren();
  for (const entry of listing) {
    const list = entry.name.includes("/") ? more : main; // the run's own files first
    const li = document.createElement("li");
    const button = document.createElement("button");
    button.type = "button";
    button.className = "linklike";
    button.textContent = `${entry.name} (${entry.size} bytes)`;
    button.addEventListener("click", async () => {
      const url = URL.createObjectURL(await artifactBlob(jobId, entry.name));
      const a = document.createElement("a");
      a.href = url;
      a.download = entry.name.split("/").pop();
      a.click();
      setTimeout(() => URL.revokeObjectURL(url), 10_000);
    });
    li.append(button);
    list.append(li);
  }
}

/** Mark the light on the annotated photo (through the job's cameras) with the residuals. */
async function lightOnPhoto(jobId, names, light) {
  const view = annotatedView();
  if (!view || !names.has("cameras/cameras.txt") || !names.has("cameras/images.txt")) return;
  const text = async (name) => (await artifactBlob(jobId, name)).text();
  const cams = parseColmap(await text("cameras/cameras.txt"), await text("cameras/images.txt"));
  const cam = cams[view];
  if (!cam) return;
  const { pixel, inFront } = project(cam, light.position);
  showFit(inFront ? pixel : null, (light.fit || {}).residuals_m);
  $("results-light").dataset.lightPixel = inFront ? JSON.stringify(pixel) : "";
}

/** Show a succeeded job's results and open the placement panel on its photograph. */
export async function openResults(job, fallbackPhoto) {
  $("results-section").hidden = false;
  $("results-error").textContent = "";
  try {
    const listing = (await api(`/v1/jobs/${job.id}/artifacts`)).data;
    const names = new Set(listing.map((a) => a.name));
    showDownloads(job.id, listing);
    if (names.has("light.json")) {
      const light = await artifactJson(job.id, "light.json");
      showLight(light);
      if (light.samples && light.samples.length && light.frame) {
        $("results-polar").replaceChildren(polarPlot(light));
      }
      await lightOnPhoto(job.id, names, light);
    }
    if (names.has("materials.json")) showMaterials(await artifactJson(job.id, "materials.json"));
    if (names.has("check/errors.json")) showCheck(await artifactJson(job.id, "check/errors.json"));
    const view = job.bundle.views[0];
    if (view && names.has(`check/${view}.png`)) {
      $("results-rerender").src = URL.createObjectURL(await artifactBlob(job.id, `check/${view}.png`));
      $("results-rerender").hidden = false;
    }
    const base = names.has("render_0.png")
      ? URL.createObjectURL(await artifactBlob(job.id, "render_0.png"))
      : fallbackPhoto;
    if (base && job.bundle.views.length) openPlacement(job.id, job.bundle.views[0], base);
  } catch (err) {
    $("results-error").textContent = err.toText ? err.toText() : String(err);
  }
}
