// The Job page: status and progress, a finished run's policy (and a button that evaluates it),
// the learning curve growing from the event stream, the evaluations, the checkpoints with
// downloads, an eval job's replay GIF, the hyperparameters, and cancel / resume / delete.

import { ApiError, api, blobUrl, download } from "./api.js";
import { LearningCurve } from "./chart.js";
import { badge, bytes, duration, esc, num, origin, progressBar, shortId, value } from "./format.js";
import { followJob } from "./sse.js";

const CONFIG = JSON.parse(document.getElementById("kerb-config").textContent);
const REFRESH_MS = 2000;
const FINAL = ["succeeded", "failed", "cancelled"];

function layout(id) {
  return `<section class="card" id="job-head"></section>
  <section class="card"><div class="toolbar"><h2 id="curve-title">Learning curve</h2><span class="spacer"></span>
    <label><input type="checkbox" id="show-human"> human line (${esc(CONFIG.human_return)})</label>
    <a class="button" href="#/compare/${esc(id)}">Compare…</a></div>
    <div id="curve" class="chart"></div></section>
  <div class="columns">
    <section class="card"><h2>Evaluations</h2><div id="evaluations"></div></section>
    <section class="card"><h2 id="side-title">Checkpoints</h2><div id="side"></div></section>
  </div>
  <section class="card"><h2 id="settings-title">Hyperparameters</h2><div id="settings" class="settings"></div></section>`;
}

function actions(job) {
  const can = {
    cancel: job.status === "queued" || job.status === "running",
    resume: job.status === "cancelled" || job.status === "failed",
    delete: FINAL.includes(job.status),
  };
  return Object.entries(can).map(([action, enabled]) =>
    `<button data-action="${action}" ${enabled ? "" : "disabled"} class="${action === "delete" ? "danger" : ""}">${action}</button>`).join("");
}

function head(job) {
  const p = job.progress;
  const facts = [
    ["kind", esc(job.kind)], ["preset", origin(job)], ["seed", esc(job.seed)],
    ["ETA", duration(p.eta_seconds)], ["steps/s", num(p.steps_per_second, 0)],
    ["latest", num(job.latest_return)], ["best", num(job.best_return)],
    ["worker", esc(job.lease.owner ?? "—")], ["attempts", esc(job.attempts)],
  ];
  return `<div class="toolbar"><h1>Job <span class="mono">${esc(shortId(job.id))}</span></h1>${badge(job.status)}
      ${job.cancel_requested && job.status === "running" ? '<span class="muted">cancelling…</span>' : ""}
      <span class="spacer"></span><span class="actions">${actions(job)}</span></div>
    <div class="progress-row">${progressBar(p.episodes_done, p.episodes_total)}</div>
    <dl class="facts">${facts.map(([k, v]) => `<div><dt>${k}</dt><dd>${v}</dd></div>`).join("")}</dl>
    <p class="mono small muted">${esc(job.id)}</p>
    ${job.policy ? policyBlock(job.policy) : ""}
    ${job.error ? `<p class="field-error">${esc(job.error)}</p>` : ""}
    <p class="field-error" id="action-error"></p>`;
}

/** What a finished run plays: its rule and the checkpoints it chose, best first. */
function policyBlock(policy) {
  const members = policy.members.map((m) => `<tr><td class="mono">${esc(m.checkpoint)}</td>
    <td class="num">${m.episode}</td><td class="num">${num(m.validation_mean)}</td></tr>`).join("");
  return `<div id="policy"><div class="toolbar"><h2>Policy <span class="mono" id="policy-rule">${esc(policy.rule)}</span></h2>
      <span class="spacer"></span><button data-action="evaluate-policy">evaluate on the test tracks</button></div>
    <table><thead><tr><th>checkpoint</th><th class="num">episode</th><th class="num">validation mean</th></tr></thead>
    <tbody>${members}</tbody></table></div>`;
}

function evaluationTable(evaluations) {
  if (!evaluations.size) return '<p class="muted">None yet.</p>';
  const rows = [...evaluations.values()].sort((a, b) => a.episode - b.episode).map((e) => {
    const s = e.summary;
    return `<tr><td class="num">${e.episode}</td><td>${esc(e.rules)}</td><td class="num">${num(s.mean)} ± ${num(s.std)}</td>
      <td class="num">${num(s.min)}</td><td class="num">${num(s.max)}</td><td class="num">${s.count}</td></tr>`;
  }).join("");
  return `<table><thead><tr><th class="num">after episode</th><th>rules</th><th class="num">mean ± std</th>
    <th class="num">min</th><th class="num">max</th><th class="num">episodes</th></tr></thead><tbody>${rows}</tbody></table>`;
}

function checkpointTable(checkpoints) {
  if (!checkpoints.length) return '<p class="muted">None yet.</p>';
  const rows = checkpoints.map((c) => `<tr><td>${esc(c.kind)}</td><td class="num">${c.episode}</td>
    <td class="num">${c.global_step}</td><td class="num">${num(c.eval_mean_return)}</td><td class="num">${bytes(c.size_bytes)}</td>
    <td><button class="small" data-download="${esc(c.download)}" data-name="${esc(`${shortId(c.job_id)}-${c.kind}-${c.episode}.safetensors`)}">download</button></td></tr>`).join("");
  return `<table><thead><tr><th>slot</th><th class="num">episode</th><th class="num">step</th>
    <th class="num">eval mean</th><th class="num">size</th><th></th></tr></thead><tbody>${rows}</tbody></table>`;
}

function settingsTable(settings) {
  const entries = Object.entries(settings ?? {});
  return `<table><tbody>${entries.map(([k, v]) => `<tr><th>${esc(k)}</th><td class="mono">${esc(value(v))}</td></tr>`).join("")}</tbody></table>`;
}

/** What the page holds and redraws. */
class JobView {
  constructor(view, id, signal) {
    this.view = view;
    this.id = id;
    this.signal = signal;
    this.job = null;
    this.evaluations = new Map();
    this.lastRefresh = 0;
    this.curve = new LearningCurve(view.querySelector("#curve"), {
      window: CONFIG.average_window, human: CONFIG.human_return,
    });
    view.querySelector("#show-human").onchange = (e) => this.curve.showHuman(e.target.checked);
    view.querySelector("#job-head").onclick = (e) => this.act(e.target.dataset.action);
    view.querySelector("#side").onclick = (e) => this.download(e.target.dataset);
  }

  async refresh() {
    this.lastRefresh = Date.now();
    this.job = await api(`/v1/jobs/${encodeURIComponent(this.id)}`);
    this.view.querySelector("#job-head").innerHTML = head(this.job);
    this.view.dataset.status = this.job.status;
    if (this.job.kind === "train") await this.showCheckpoints();
    else await this.showEvaluation();
  }

  /** Refreshes the header at most every REFRESH_MS while events pour in. */
  refreshSoon() {
    if (this.timer) return;
    const wait = Math.max(0, REFRESH_MS - (Date.now() - this.lastRefresh));
    this.timer = setTimeout(() => { this.timer = null; this.refresh().catch(() => {}); }, wait);
  }

  async showCheckpoints() {
    const { checkpoints } = await api(`/v1/jobs/${encodeURIComponent(this.id)}/checkpoints`);
    this.view.querySelector("#side").innerHTML = checkpointTable(checkpoints);
  }

  /** An eval job: its summary and, when recorded, the replay of its first episode. */
  async showEvaluation() {
    const job = this.job;
    this.view.querySelector("#side-title").textContent = "Replay";
    this.view.querySelector("#curve-title").textContent = "Return per evaluation episode";
    const side = this.view.querySelector("#side");
    if (!job.evaluation?.record) side.innerHTML = '<p class="muted">Not recorded (submit with “record”).</p>';
    else if (job.status !== "succeeded") side.innerHTML = '<p class="muted">The GIF is kept when the job succeeds.</p>';
    else if (!side.querySelector("img")) {
      side.innerHTML = `<img id="replay" alt="replay of the first episode" src="${await blobUrl(`/v1/jobs/${encodeURIComponent(job.id)}/replay.gif`)}">`;
    }
    if (job.status === "succeeded" && !this.evaluations.size) {
      const summary = await api(`/v1/jobs/${encodeURIComponent(job.id)}/summary`).catch(() => null);
      if (summary) this.onEvent({ type: "evaluation", record: { episode: job.progress.episodes_done, rules: job.evaluation.rules, summary } });
    }
  }

  onEvent(event) {
    if (event.type === "episode") this.curve.addEpisode(event.record);
    if (event.type === "evaluation") {
      this.evaluations.set(event.record.episode, event.record);
      this.curve.addEvaluation(event.record);
      this.view.querySelector("#evaluations").innerHTML = evaluationTable(this.evaluations);
    }
    if (event.type === "status") this.refresh().catch(() => {});
    else this.refreshSoon();
  }

  async act(action) {
    if (!action) return;
    const path = `/v1/jobs/${encodeURIComponent(this.id)}`;
    if (action === "delete" && !confirm("Delete this job, its episodes and its files?")) return;
    try {
      if (action === "evaluate-policy") {
        const job = await api("/v1/jobs", {
          method: "POST", body: { kind: "eval", policy: { job_id: this.id }, tracks: "test" },
        });
        location.hash = `#/job/${encodeURIComponent(job.id)}`;
        return;
      }
      if (action === "delete") {
        await api(path, { method: "DELETE" });
        location.hash = "#/jobs";
        return;
      }
      await api(`${path}/${action}`, { method: "POST" });
      await this.refresh();
      if (action === "resume") this.follow();
    } catch (error) {
      const message = error instanceof ApiError ? `${error.code}: ${error.message}` : String(error);
      this.view.querySelector("#action-error").textContent = message;
    }
  }

  async download({ download: path, name }) {
    if (path) await download(path, name).catch((e) => alert(e.message));
  }

  follow() {
    followJob(this.id, (e) => this.onEvent(e), this.signal);
  }
}

/** Renders the Job page of `id` into `view`. */
export async function jobPage(view, id, signal) {
  view.innerHTML = layout(id);
  const page = new JobView(view, id, signal);
  signal.addEventListener("abort", () => { page.curve.destroy(); clearTimeout(page.timer); });
  try {
    await page.refresh();
  } catch (error) {
    view.innerHTML = `<section class="card"><p class="field-error">${esc(error.message)}</p><a href="#/jobs">All jobs</a></section>`;
    return;
  }
  const job = page.job;
  view.querySelector("#settings-title").textContent = job.kind === "train" ? "Hyperparameters" : "Evaluation settings";
  view.querySelector("#settings").innerHTML = settingsTable(job.kind === "train" ? job.hyperparameters : job.evaluation);
  view.querySelector("#evaluations").innerHTML = evaluationTable(page.evaluations);
  page.follow();
}
