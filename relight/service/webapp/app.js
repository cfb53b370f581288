// The relight web app: API key, jobs, a new scene (folder or archive -> resumable upload ->
// a job), and the job's stages live from its event stream.

import { api, apiKey, setApiKey, streamEvents } from "/app/api.js";
import { uploadBundle } from "/app/upload.js";
import { zipStored } from "/app/zip.js";
import { wirePlacement } from "/app/place.js";
import { openResults } from "/app/results.js";
import {
  annotatedManifest, currentAnnotator, openAnnotation, showProblems, showStageError,
} from "/app/annotate-ui.js";

const $ = (id) => document.getElementById(id);
let picked = null; // {files: [{path, file}]} for a folder, or {archive: File}
let watching = null; // AbortController of the event stream shown

// ---- the key ---------------------------------------------------------------------------
function showKeyState() {
  const key = apiKey();
  $("api-key").value = key;
  $("key-status").textContent = key ? "A key is stored in this browser." : "No key yet: enter yours.";
}

$("key-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  setApiKey($("api-key").value.trim());
  showKeyState();
  await refreshJobs();
});
$("key-forget").addEventListener("click", () => { setApiKey(""); showKeyState(); });

// ---- the jobs --------------------------------------------------------------------------
function cell(row, text, className) {
  const td = row.insertCell();
  td.textContent = text;
  if (className) td.className = className;
  return td;
}

async function refreshJobs() {
  const body = $("jobs").tBodies[0];
  if (!apiKey()) { $("jobs-status").textContent = "Enter a key to see your jobs."; return; }
  try {
    const jobs = await api("/v1/jobs");
    body.replaceChildren();
    for (const job of jobs.data) {
      const row = body.insertRow();
      const link = document.createElement("button");
      link.type = "button";
      link.className = "linklike";
      link.textContent = job.name || job.id.slice(0, 8);
      link.title = job.id;
      link.addEventListener("click", () => watchJob(job.id));
      row.insertCell().append(link);
      cell(row, job.state, `status-${job.state}`);
      cell(row, new Date(job.created_at).toLocaleString());
      cell(row, `${Math.round(job.progress * 100)} %`);
    }
    $("jobs-status").textContent = `${jobs.count} job(s).`;
  } catch (err) {
    $("jobs-status").textContent = err.toText ? err.toText() : String(err);
  }
}
$("jobs-refresh").addEventListener("click", refreshJobs);

// ---- picking a scene -------------------------------------------------------------------
/** Paths relative to the bundle's root: drop the one folder every path starts with. */
function bundlePaths(items) {
  const tops = new Set(items.map((it) => it.path.split("/")[0]));
  const nested = items.every((it) => it.path.includes("/"));
  if (tops.size === 1 && nested) {
    const cut = [...tops][0].length + 1;
    return items.map((it) => ({ path: it.path.slice(cut), file: it.file }));
  }
  return items;
}

async function pick(selection) {
  picked = selection;
  $("new-error").textContent = "";
  if (selection.archive) {
    $("picked-summary").textContent = `Archive ${selection.archive.name} (${selection.archive.size} bytes).`;
  } else {
    const bytes = selection.files.reduce((n, it) => n + it.file.size, 0);
    const manifest = selection.files.some((it) => it.path === "scene.json");
    $("picked-summary").textContent = `Folder: ${selection.files.length} files, ${bytes} bytes` +
      (manifest ? ", with scene.json." : ".");
    if (!manifest) $("new-error").textContent = "scene.json: the folder has no manifest at its top.";
    else await openFolderManifest(selection.files);
  }
  $("picked").hidden = false;
  $("upload-start").focus();
}

async function openFolderManifest(files) {
  const text = await files.find((it) => it.path === "scene.json").file.text();
  let manifest;
  try {
    manifest = JSON.parse(text);
  } catch (err) {
    $("new-error").textContent = `scene.json: invalid JSON (${err.message})`;
    return;
  }
  if (!Array.isArray(manifest.views) || !manifest.views.length) return;
  try {
    await openAnnotation(manifest, files);
  } catch (err) {
    $("new-error").textContent = `the photo could not be shown (${err.message})`;
  }
}

$("pick-folder").addEventListener("change", (event) => {
  const files = [...event.target.files].map((file) => ({ path: file.webkitRelativePath || file.name, file }));
  if (files.length) pick({ files: bundlePaths(files) });
});
$("pick-archive").addEventListener("change", (event) => {
  const file = event.target.files[0];
  if (file) pick({ archive: file });
});

async function entryFiles(entry, prefix) {
  if (entry.isFile) {
    const file = await new Promise((ok, bad) => entry.file(ok, bad));
    return [{ path: prefix + entry.name, file }];
  }
  const reader = entry.createReader();
  const out = [];
  for (;;) {
    const batch = await new Promise((ok, bad) => reader.readEntries(ok, bad));
    if (!batch.length) return out;
    for (const child of batch) out.push(...(await entryFiles(child, `${prefix}${entry.name}/`)));
  }
}

const zone = $("drop-zone");
zone.addEventListener("dragover", (event) => { event.preventDefault(); zone.classList.add("over"); });
zone.addEventListener("dragleave", () => zone.classList.remove("over"));
zone.addEventListener("drop", async (event) => {
  event.preventDefault();
  zone.classList.remove("over");
  const entries = [...event.dataTransfer.items].map((it) => it.webkitGetAsEntry && it.webkitGetAsEntry()).filter(Boolean);
  const files = [...event.dataTransfer.files];
  if (files.length === 1 && /\.(zip|tar)$/i.test(files[0].name) && !(entries[0] && entries[0].isDirectory)) {
    pick({ archive: files[0] });
    return;
  }
  const items = [];
  for (const entry of entries) items.push(...(await entryFiles(entry, "")));
  if (items.length) pick({ files: bundlePaths(items) });
});

// ---- uploading -------------------------------------------------------------------------
async function archiveOf(selection) {
  if (selection.archive) return { blob: selection.archive, filename: selection.archive.name };
  const entries = [];
  const manifest = annotatedManifest();
  for (const { path, file } of selection.files) {
    const bytes = path === "scene.json" && manifest
      ? new TextEncoder().encode(JSON.stringify(manifest, null, 2))
      : new Uint8Array(await file.arrayBuffer());
    entries.push({ path, bytes });
  }
  return { blob: zipStored(entries), filename: "bundle.zip" };
}

$("upload-start").addEventListener("click", async () => {
  if (!picked) return;
  const button = $("upload-start");
  button.disabled = true;
  $("new-error").textContent = "";
  $("upload").hidden = false;
  try {
    const { blob, filename } = await archiveOf(picked);
    const set = $("job-set").value.split("\n").map((l) => l.trim()).filter(Boolean);
    const options = { name: $("job-name").value.trim(), set };
    const job = await uploadBundle(blob, filename, options, (sent, total) => {
      $("upload-progress").value = total ? sent / total : 1;
      $("upload-text").textContent = `${sent} / ${total} bytes`;
    });
    $("upload-text").textContent = `Uploaded: job ${job.id}`;
    refreshJobs();
    watchJob(job.id);
  } catch (err) {
    if (err.problems && err.problems.length && !picked.archive) {
      const rest = showProblems(err.problems);
      err.problems = rest;
      if (!rest.length) err.message += " (shown at the annotations)";
    }
    $("new-error").textContent = err.toText ? err.toText() : String(err);
  } finally {
    button.disabled = false;
  }
});

// ---- one job, live ---------------------------------------------------------------------
function figuresText(stage) {
  if (stage.error) return stage.error;
  const figures = Object.entries(stage.figures || {}).map(([k, v]) => `${k}: ${typeof v === "object" ? JSON.stringify(v) : v}`);
  const parts = [];
  if (stage.reason) parts.push(stage.reason);
  if (stage.message) parts.push(stage.message);
  if (stage.status === "running" && stage.progress) parts.push(`${Math.round(stage.progress * 100)} %`);
  return [...parts, ...figures].join("; ");
}

let resultsOf = null; // the job whose results are shown

export function showJob(job) {
  $("job-section").hidden = false;
  $("job-section").dataset.jobId = job.id;
  $("job-id").textContent = job.name ? `${job.name} (${job.id})` : job.id;
  $("job-state").textContent = job.state;
  $("job-state").className = `status-${job.state}`;
  $("job-progress").textContent = `${Math.round(job.progress * 100)} % of stages`;
  $("job-error").textContent = job.error
    ? [job.error.detail, ...(job.error.problems || []).map((p) => `  ${p.where}: ${p.message}`)].join("\n")
    : "";
  const body = $("stages").tBodies[0];
  body.replaceChildren();
  for (const stage of job.stages) {
    const row = body.insertRow();
    row.dataset.stage = stage.name;
    cell(row, stage.name);
    cell(row, stage.status, `status-${stage.status.replace(" ", "-")}`);
    cell(row, stage.seconds ? stage.seconds.toFixed(2) : "");
    cell(row, figuresText(stage), stage.error ? "figures error" : "figures");
    showStageError(stage);
  }
  if (job.state === "succeeded" && resultsOf !== job.id) {
    resultsOf = job.id;
    openResults(job, pickedPhotoUrl());
  }
}

async function watchJob(jobId) {
  if (watching) watching.abort();
  const controller = new AbortController();
  watching = controller;
  try {
    showJob(await api(`/v1/jobs/${jobId}`));
    await streamEvents(`/v1/jobs/${jobId}/events`, (event, data) => {
      if (controller.signal.aborted) return;
      if (event === "status") showJob(data);
      if (event === "end") refreshJobs();
    }, controller.signal);
  } catch (err) {
    if (!controller.signal.aborted) $("job-error").textContent = err.toText ? err.toText() : String(err);
  }
}

function pickedPhotoUrl() {
  const image = currentAnnotator() && currentAnnotator().image;
  return image ? image.src : null;
}

wirePlacement();
window.relightApp = { annotator: currentAnnotator };
showKeyState();
refreshJobs();
