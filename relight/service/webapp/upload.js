// Resumable upload of one archive through /v1/uploads: the whole file's SHA-256 and every
// part's (WebCrypto), parts PUT at their offset; an interrupted upload of the same bytes
// continues where the server says it stopped (the upload id is remembered per SHA-256).

import { api, ApiError } from "/app/api.js";

export const PART_BYTES = 1 << 20;
const RESUME_STORAGE = "relight.uploads";

/** Lowercase hex SHA-256 of an ArrayBuffer or typed array. */
export async function sha256Hex(data) {
  if (!(globalThis.crypto && crypto.subtle)) {
    throw new ApiError(0, "this page needs WebCrypto: open it over HTTPS or on localhost");
  }
  const digest = await crypto.subtle.digest("SHA-256", data);
  return Array.from(new Uint8Array(digest), (b) => b.toString(16).padStart(2, "0")).join("");
}

function remembered() {
  try { return JSON.parse(localStorage.getItem(RESUME_STORAGE) || "{}"); } catch (_) { return {}; }
}

function remember(sha, uploadId) {
  const all = remembered();
  if (uploadId) all[sha] = uploadId; else delete all[sha];
  localStorage.setItem(RESUME_STORAGE, JSON.stringify(all));
}

async function openUpload(blob, filename, sha) {
  const previous = remembered()[sha];
  if (previous) {
    try {
      const upload = await api(`/v1/uploads/${previous}`);
      if (upload.state === "open" && upload.size === blob.size) return upload;
    } catch (err) {
      if (!(err instanceof ApiError) || err.status !== 404) throw err;
    }
  }
  const upload = await api("/v1/uploads", { method: "POST", json: { filename, size: blob.size, sha256: sha } });
  remember(sha, upload.id);
  return upload;
}

/**
 * Upload `blob` as `filename` and commit it as a job with `options` ({name, set: ["STAGE.PARAM=V"]});
 * onProgress(sent, total) after every part. Resolves to the job (the commit's answer).
 */
export async function uploadBundle(blob, filename, options, onProgress) {
  const sha = await sha256Hex(await blob.arrayBuffer());
  const upload = await openUpload(blob, filename, sha);
  let offset = upload.received;
  onProgress(offset, blob.size);
  while (offset < blob.size) {
    const part = await blob.slice(offset, offset + PART_BYTES).arrayBuffer();
    const answer = await api(`/v1/uploads/${upload.id}/parts?offset=${offset}`, {
      method: "PUT",
      body: part,
      headers: { "Content-Type": "application/octet-stream", "X-Part-SHA256": await sha256Hex(part) },
    });
    offset = answer.received;
    onProgress(offset, blob.size);
  }
  const spec = {};
  if (options.name) spec.name = options.name;
  if (options.set && options.set.length) spec.set = options.set;
  const job = await api(`/v1/uploads/${upload.id}/commit`, { method: "POST", json: spec });
  remember(sha, null);
  return job;
}
