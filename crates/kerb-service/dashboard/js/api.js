// Every request to the API goes through here: it adds the tab's bearer token, and on a 401
// asks for one (one dialog at a time, whatever the number of waiting requests) and retries.
// The token lives in sessionStorage: this tab only, gone when it closes.

const KEY = "kerb.token";

/** The token this tab sends, or null. */
export function token() {
  return sessionStorage.getItem(KEY);
}

/** Forgets the token (the next request asks again if the service wants one). */
export function forgetToken() {
  sessionStorage.removeItem(KEY);
  document.getElementById("forget-token").hidden = true;
}

/** The API's error body `{"error": {code, message, field}}` as an exception. */
export class ApiError extends Error {
  constructor(status, body) {
    const error = (body && body.error) || {};
    super(error.message || `HTTP ${status}`);
    this.status = status;
    this.code = error.code || "http_error";
    this.field = error.field || null;
  }
}

let asking = null;

/** Shows the token dialog and resolves once a token has been entered. */
function askToken(wasWrong) {
  asking ??= new Promise((resolve) => {
    const dialog = document.getElementById("token-dialog");
    const form = document.getElementById("token-form");
    document.getElementById("token-error").textContent = wasWrong
      ? "The service refused that token." : "";
    form.onsubmit = (event) => {
      event.preventDefault();
      sessionStorage.setItem(KEY, form.elements.token.value.trim());
      form.reset();
      dialog.close();
      document.getElementById("forget-token").hidden = false;
      asking = null;
      resolve();
    };
    dialog.showModal();
  });
  return asking;
}

function withToken(headers = {}) {
  const t = token();
  return t ? { ...headers, Authorization: `Bearer ${t}` } : headers;
}

/** fetch() with the token; a 401 asks for a token and tries again. */
export async function request(path, options = {}) {
  for (;;) {
    const response = await fetch(path, { ...options, headers: withToken(options.headers) });
    if (response.status !== 401) return response;
    await askToken(token() !== null);
  }
}

async function failure(response) {
  const body = await response.json().catch(() => null);
  return new ApiError(response.status, body);
}

/** A JSON request; resolves to the parsed body, rejects with an ApiError. */
export async function api(path, { method = "GET", body } = {}) {
  const options = { method };
  if (body !== undefined) {
    options.headers = { "content-type": "application/json" };
    options.body = JSON.stringify(body);
  }
  const response = await request(path, options);
  if (!response.ok) throw await failure(response);
  const text = await response.text();
  return text ? JSON.parse(text) : null;
}

/** An object URL of what `path` serves (a GIF, a checkpoint): links cannot carry the token. */
export async function blobUrl(path) {
  const response = await request(path);
  if (!response.ok) throw await failure(response);
  return URL.createObjectURL(await response.blob());
}

/** Downloads what `path` serves as a file called `name`. */
export async function download(path, name) {
  const url = await blobUrl(path);
  const link = Object.assign(document.createElement("a"), { href: url, download: name });
  document.body.append(link);
  link.click();
  link.remove();
  setTimeout(() => URL.revokeObjectURL(url), 60_000);
}

/** Every job, newest first, following the API's cursor 100 at a time; `onPage` sees each page. */
export async function allJobs(onPage, signal) {
  const jobs = [];
  let cursor = null;
  do {
    const query = cursor ? `&cursor=${encodeURIComponent(cursor)}` : "";
    const page = await api(`/v1/jobs?limit=100${query}`);
    if (signal?.aborted) break;
    jobs.push(...page.jobs);
    onPage?.(page.jobs);
    cursor = page.next_cursor;
  } while (cursor);
  return jobs;
}
