// The Jobs page: every job in one table, filtered by status, kept up to date by polling.
//
// Loading follows the API's cursor 100 jobs a page and renders once per page (one innerHTML
// for the table body). Updates are cheap for the server and the browser: every 2 s the page
// asks only for the running jobs and the newest page (new submissions), and looks up alone
// each job that stopped running; every 30 s it reloads everything, for changes made elsewhere
// to jobs that were not running. A row whose content did not change is not touched.

import { api, allJobs } from "./api.js";
import { age, badge, duration, esc, num, origin, progressBar, shortId } from "./format.js";

const STATUSES = ["queued", "running", "succeeded", "failed", "cancelled"];
const POLL_MS = 2000;
const RELOAD_MS = 30_000;

function row(job, selected) {
  const p = job.progress;
  return `<td><input type="checkbox" data-select="${esc(job.id)}" ${selected ? "checked" : ""} aria-label="select"></td>`
    + `<td><a href="#/job/${esc(job.id)}" class="mono">${esc(shortId(job.id))}</a></td>`
    + `<td>${esc(job.kind)}</td><td>${badge(job.status)}</td><td>${origin(job)}</td>`
    + `<td class="num">${esc(job.seed)}</td><td class="progress-cell">${progressBar(p.episodes_done, p.episodes_total)}</td>`
    + `<td class="num">${duration(p.eta_seconds)}</td>`
    + `<td class="num">${num(job.latest_return)}</td><td class="num">${num(job.best_return)}</td>`
    + `<td class="mono small worker" title="${esc(job.lease.owner ?? "")}">${esc(job.lease.owner ?? "")}</td><td class="small muted">${esc(age(job.created_at))}</td>`;
}

const HEAD = `<tr><th></th><th>job</th><th>kind</th><th>status</th><th>preset</th><th class="num">seed</th>
  <th>progress</th><th class="num">ETA</th><th class="num">latest</th><th class="num">best</th>
  <th>worker</th><th>submitted</th></tr>`;

/** The page's state: every job by id, newest first, and what is drawn. */
class JobTable {
  constructor(root, filter) {
    this.root = root;
    this.filter = filter;
    this.jobs = new Map();
    this.selected = new Set();
    this.drawn = new Map();
  }

  /** Adds or replaces jobs; new ones are placed by submission time (newest first). */
  merge(jobs) {
    let fresh = false;
    for (const job of jobs) {
      fresh ||= !this.jobs.has(job.id);
      this.jobs.set(job.id, job);
    }
    if (fresh) {
      const sorted = [...this.jobs.values()].sort((a, b) => (a.queued_at < b.queued_at ? 1 : -1));
      this.jobs = new Map(sorted.map((j) => [j.id, j]));
    }
    return fresh;
  }

  /** Everything anew (a full reload: jobs deleted elsewhere go away). */
  replace(jobs) {
    this.jobs = new Map();
    this.merge(jobs);
    this.render();
  }

  visible() {
    return [...this.jobs.values()].filter((j) => !this.filter || j.status === this.filter);
  }

  /** Rebuilds the body in one go. */
  render() {
    const jobs = this.visible();
    this.drawn = new Map(jobs.map((j) => [j.id, row(j, this.selected.has(j.id))]));
    const body = jobs.map((j) => `<tr data-id="${esc(j.id)}">${this.drawn.get(j.id)}</tr>`).join("");
    this.root.querySelector("tbody").innerHTML = body || `<tr><td colspan="12" class="muted empty">No jobs${this.filter ? ` ${esc(this.filter)}` : ""}. <a href="#/submit">Submit one</a>.</td></tr>`;
    this.count();
  }

  /** Rewrites the rows whose content changed, and nothing else. */
  update(jobs) {
    if (this.merge(jobs)) return this.render();
    for (const job of jobs) {
      const shown = this.drawn.has(job.id);
      if (shown !== (!this.filter || job.status === this.filter)) return this.render();
      const html = row(job, this.selected.has(job.id));
      if (!shown || this.drawn.get(job.id) === html) continue;
      this.drawn.set(job.id, html);
      this.root.querySelector(`tr[data-id="${CSS.escape(job.id)}"]`).innerHTML = html;
    }
    this.count();
  }

  count() {
    const running = [...this.jobs.values()].filter((j) => j.status === "running").length;
    this.root.querySelector(".count").textContent =
      `${this.visible().length} of ${this.jobs.size} jobs · ${running} running`;
    const compare = this.root.querySelector("#compare-selected");
    compare.disabled = this.selected.size < 2;
    compare.textContent = `Compare selected (${this.selected.size})`;
  }
}

function layout(filter) {
  const options = ["", ...STATUSES].map((s) =>
    `<option value="${s}" ${s === filter ? "selected" : ""}>${s || "all statuses"}</option>`).join("");
  return `<section class="card">
    <div class="toolbar"><h1>Jobs</h1><span class="count muted"></span><span class="spacer"></span>
      <label>Status <select id="status-filter">${options}</select></label>
      <button id="compare-selected" disabled>Compare selected</button>
      <a class="button primary" href="#/submit">New job</a></div>
    <div class="table-wrap"><table class="jobs"><thead>${HEAD}</thead><tbody></tbody></table></div>
  </section>`;
}

/** One round of updates: running jobs, the newest page, and each job that stopped running. */
async function poll(table) {
  const [running, newest] = await Promise.all([
    api("/v1/jobs?status=running&limit=100"), api("/v1/jobs?limit=20"),
  ]);
  const seen = new Set([...running.jobs, ...newest.jobs].map((j) => j.id));
  const stopped = running.next_cursor ? [] : [...table.jobs.values()]
    .filter((j) => j.status === "running" && !seen.has(j.id));
  const finished = await Promise.all(stopped.map((j) => api(`/v1/jobs/${j.id}`).catch(() => null)));
  table.update([...running.jobs, ...newest.jobs, ...finished.filter(Boolean)]);
}

/** Renders the Jobs page into `view`; `query.status` filters. */
export async function jobsPage(view, query, signal) {
  const filter = STATUSES.includes(query.get("status")) ? query.get("status") : "";
  view.innerHTML = layout(filter);
  const root = view.querySelector("section");
  const table = new JobTable(root, filter);
  root.querySelector("#status-filter").onchange = (e) => {
    location.hash = e.target.value ? `#/jobs?status=${e.target.value}` : "#/jobs";
  };
  root.querySelector("tbody").onchange = (e) => {
    const id = e.target.dataset.select;
    if (!id) return;
    e.target.checked ? table.selected.add(id) : table.selected.delete(id);
    table.count();
  };
  root.querySelector("#compare-selected").onclick = () => {
    location.hash = `#/compare/${[...table.selected].join(",")}`;
  };
  const started = performance.now();
  await allJobs((page) => { table.merge(page); table.render(); }, signal);
  if (signal.aborted) return;
  table.render();
  view.dataset.loadMs = (performance.now() - started).toFixed(0);
  view.dataset.loaded = String(table.jobs.size);
  const timer = setInterval(() => poll(table).catch(() => {}), POLL_MS);
  const reload = setInterval(() => allJobs(null, signal).then((all) => table.replace(all)).catch(() => {}), RELOAD_MS);
  signal.addEventListener("abort", () => { clearInterval(timer); clearInterval(reload); });
}
