// Small formatting helpers shared by the pages; every value put into HTML passes `esc`.

const ENTITIES = { "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" };

/** `value` as text safe inside HTML (elements and quoted attributes). */
export function esc(value) {
  return String(value ?? "").replace(/[&<>"']/g, (c) => ENTITIES[c]);
}

/** A number with `digits` decimals, or a dash. */
export function num(value, digits = 1) {
  return Number.isFinite(value) ? value.toFixed(digits) : "—";
}

/** Seconds as "1h 02m", "3m 20s" or "42s". */
export function duration(seconds) {
  if (!Number.isFinite(seconds)) return "—";
  const s = Math.round(seconds);
  if (s >= 3600) return `${Math.floor(s / 3600)}h ${String(Math.floor(s / 60) % 60).padStart(2, "0")}m`;
  if (s >= 60) return `${Math.floor(s / 60)}m ${String(s % 60).padStart(2, "0")}s`;
  return `${s}s`;
}

/** Bytes as KiB or MiB. */
export function bytes(n) {
  return n >= 1 << 20 ? `${(n / (1 << 20)).toFixed(1)} MiB` : `${(n / 1024).toFixed(0)} KiB`;
}

/** The first block of a UUID, enough to tell jobs apart on a page. */
export function shortId(id) {
  return String(id).slice(0, 8);
}

/** A status as a coloured badge. */
export function badge(status) {
  return `<span class="badge ${esc(status)}">${esc(status)}</span>`;
}

/** A progress bar for `done` of `total`. */
export function progressBar(done, total) {
  const share = total > 0 ? Math.min(1, done / total) : 0;
  return `<div class="progress" title="${done} of ${total}"><div style="width:${(share * 100).toFixed(1)}%"></div></div>`
    + `<span class="progress-text">${done}/${total}</span>`;
}

/** What a job trains from or evaluates: the preset, or the checkpoint's job. */
export function origin(job) {
  if (job.kind === "train") return esc(job.request?.preset ?? "seed");
  const checkpoint = job.request?.checkpoint;
  return checkpoint ? `eval of ${esc(shortId(checkpoint.job_id))} (${esc(checkpoint.which)})` : "eval";
}

/** A hyperparameter value as written in the tables. */
export function value(v) {
  return v === null || v === undefined ? "—" : typeof v === "object" ? JSON.stringify(v) : String(v);
}

/** "12 s ago" style age of an ISO timestamp. */
export function age(iso) {
  if (!iso) return "—";
  const seconds = (Date.now() - Date.parse(iso)) / 1000;
  return seconds < 5 ? "just now" : `${duration(seconds)} ago`;
}
