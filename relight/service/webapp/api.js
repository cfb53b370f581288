// The /v1 API with the user's key (kept in localStorage), and its errors as readable text.

const KEY_STORAGE = "relight.apiKey";

export function apiKey() {
  return localStorage.getItem(KEY_STORAGE) || "";
}

export function setApiKey(key) {
  if (key) localStorage.setItem(KEY_STORAGE, key);
  else localStorage.removeItem(KEY_STORAGE);
}

/** An API error: the HTTP status, the detail, and each problem's {where, message}. */
export class ApiError extends Error {
  constructor(status, detail, problems) {
    super(detail);
    this.status = status;
    this.problems = problems || [];
  }
  toText() {
    const lines = [`${this.status}: ${this.message}`];
    for (const p of this.problems) lines.push(`  ${p.where}: ${p.message}`);
    return lines.join("\n");
  }
}

/** fetch() on the API with X-API-Key; resolves to the parsed JSON, throws ApiError. */
export async function api(path, { method = "GET", json, body, headers = {}, raw = false } = {}) {
  const h = { "X-API-Key": apiKey(), ...headers };
  if (json !== undefined) {
    h["Content-Type"] = "application/json";
    body = JSON.stringify(json);
  }
  let response;
  try {
    response = await fetch(path, { method, headers: h, body });
  } catch (err) {
    throw new ApiError(0, `the server did not answer (${err.message})`);
  }
  if (!response.ok) {
    let detail = response.statusText;
    let problems = [];
    try {
      const error = await response.json();
      detail = typeof error.detail === "string" ? error.detail : JSON.stringify(error.detail);
      problems = error.problems || [];
    } catch (_) { /* not JSON */ }
    throw new ApiError(response.status, detail, problems);
  }
  if (raw) return response;
  return response.status === 204 ? null : response.json();
}

/**
 * Server-sent events of a job, read with fetch() (EventSource cannot send X-API-Key).
 * Calls onEvent(name, data) per event; resolves when the stream ends, or on abort.
 */
export async function streamEvents(path, onEvent, signal) {
  const response = await api(path, { raw: true, headers: { Accept: "text/event-stream" } });
  const reader = response.body.getReader();
  const decoder = new TextDecoder();
  let buffer = "";
  const abort = () => reader.cancel().catch(() => {});
  if (signal) signal.addEventListener("abort", abort);
  try {
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      buffer += decoder.decode(value, { stream: true }).replace(/\r\n/g, "\n");
      let cut;
      while ((cut = buffer.indexOf("\n\n")) >= 0) {
        const block = buffer.slice(0, cut);
        buffer = buffer.slice(cut + 2);
        let event = "message";
        const data = [];
        for (const line of block.split("\n")) {
          if (line.startsWith("event:")) event = line.slice(6).trim();
          else if (line.startsWith("data:")) data.push(line.slice(5).replace(/^ /, ""));
        }
        if (data.length) onEvent(event, JSON.parse(data.join("\n")));
      }
    }
  } finally {
    if (signal) signal.removeEventListener("abort", abort);
  }
}
