// The Experiments pages: the list (#/experiments), and one experiment (#/experiment/<id>) with
// its progress, the experiment it extends (if it does), each run's jobs and policy (linked to
// the job pages), the arms' statistics, the paired comparisons and the decision's verdict,
// refreshed until the experiment ends.

import { api } from "./api.js";
import { badge, esc, num, progressBar, shortId } from "./format.js";

const REFRESH_MS = 2000;
const FINAL = ["succeeded", "failed", "cancelled"];

function jobLink(job) {
  if (!job) return '<span class="muted">—</span>';
  return `<a href="#/job/${encodeURIComponent(job.id)}" class="mono">${esc(shortId(job.id))}</a> ${badge(job.status)}`;
}

function interval(i) {
  return i ? `[${num(i.low)}, ${num(i.high)}]` : "—";
}

function runsTable(experiment) {
  const sets = experiment.spec.evaluation?.tracks?.map((t) => t.set) ?? ["heldout", "test"];
  const rows = experiment.runs.map((r) => {
    const members = r.policy ? `${esc(r.policy.rule)} ${r.policy.members.map((m) => m.episode).join(", ")}` : "—";
    const shared = r.trained_by ? ` <span class="muted">(${esc(r.trained_by)}'s)</span>` : "";
    const evals = sets.map((s) => `<td>${jobLink(r.evaluations[s])}</td>`).join("");
    return `<tr><td>${esc(r.arm)}</td><td class="num">${r.seed}</td><td>${jobLink(r.training)}${shared}</td>
      <td class="mono">${members}</td>${evals}</tr>`;
  }).join("");
  const heads = sets.map((s) => `<th>${esc(s)} evaluation</th>`).join("");
  return `<table id="runs"><thead><tr><th>arm</th><th class="num">seed</th><th>training</th><th>policy</th>${heads}</tr></thead>
    <tbody>${rows}</tbody></table>`;
}

function armsTable(summary) {
  const rows = summary.arms.flatMap((arm) => arm.tracks.map((t) => `<tr><td>${esc(arm.name)}</td><td>${esc(t.set)}</td>
    <td class="num">${t.seeds}</td><td class="num">${num(t.mean)} ± ${num(t.standard_error)}</td><td class="num">${interval(t.interval)}</td>
    <td class="num">${num(t.interquartile_mean)}</td><td class="num">${num(t.lowest_run)}</td><td class="num">${num(t.lowest_episode)}</td></tr>`)).join("");
  if (!rows) return '<p class="muted">No run has finished yet.</p>';
  return `<table id="arms"><thead><tr><th>arm</th><th>tracks</th><th class="num">seeds</th><th class="num">mean ± s.e.</th>
    <th class="num">95 % interval</th><th class="num">IQM</th><th class="num">lowest run</th><th class="num">lowest episode</th></tr></thead>
    <tbody>${rows}</tbody></table>`;
}

function comparisons(summary) {
  const rows = summary.comparisons.flatMap((c) => c.tracks.map((t) => `<tr><td>${esc(c.arm)} − ${esc(c.baseline)}</td>
    <td>${esc(t.set)}</td><td class="num">${t.seeds.join(", ")}</td><td class="num">${num(t.mean_difference)}</td>
    <td class="num">${interval(t.interval)}</td><td class="num">${num(t.probability_of_improvement, 3)}</td></tr>`)).join("");
  if (!rows) return "";
  return `<table id="comparisons"><thead><tr><th>paired</th><th>tracks</th><th class="num">seeds</th><th class="num">mean difference</th>
    <th class="num">95 % interval</th><th class="num">P(improvement)</th></tr></thead><tbody>${rows}</tbody></table>`;
}

function verdict(experiment) {
  const decision = experiment.spec.decision;
  if (!decision) return '<p class="muted">No decision was written down.</p>';
  const v = experiment.summary.verdict;
  const rule = `adopt <b>${esc(decision.adopt)}</b> over <b>${esc(decision.over)}</b> if the ${esc(decision.statistic ?? "mean-difference")}
    of their paired ${esc(decision.tracks ?? "heldout")} differences is above ${esc(decision.above ?? 0)}`;
  if (!v) return `<p id="verdict" data-verdict="pending">Decision: ${rule}. <span class="muted">Waiting for every seed of both arms.</span></p>`;
  return `<p id="verdict" data-verdict="${v.adopted ? "adopted" : "not-adopted"}">Decision: ${rule}. Value ${num(v.value)}:
    <b>${v.adopted ? "adopted" : "not adopted"}</b>.</p>`;
}

/** An extension's line: the experiment it adds seeds to, and which seeds are whose. */
function extension(spec) {
  if (!spec.extends) return "";
  return `<p id="extends">Adds seeds ${spec.seeds.join(", ")} to
    <a href="#/experiment/${encodeURIComponent(spec.extends)}" class="mono">${esc(shortId(spec.extends))}</a>
    (its seeds ${spec.extended_seeds.join(", ")}, whose runs are listed here as they are).</p>`;
}

function experimentHtml(e) {
  const s = e.summary;
  return `<section class="card"><div class="toolbar"><h1>Experiment ${esc(e.name)}</h1>${badge(e.status)}<span class="spacer"></span>
      <span class="mono small muted">${esc(e.id)}</span></div>
    <div class="progress-row">${progressBar(s.runs_done, s.runs_total)}</div>
    ${extension(e.spec)}
    ${verdict(e)}</section>
  <section class="card"><h2>Runs</h2>${runsTable(e)}</section>
  <section class="card"><h2>Arms</h2>${armsTable(s)}${comparisons(s)}
    <p class="small muted">Intervals: 95 % percentile bootstrap, ${s.statistics.resamples} resamples (per arm over seeds; paired over seeds, then tracks).</p></section>`;
}

/** Renders experiment `id` into `view`, refreshing until it ends or the page is left. */
export async function experimentPage(view, id, signal) {
  const path = `/v1/experiments/${encodeURIComponent(id)}`;
  for (;;) {
    const experiment = await api(path);
    if (signal.aborted) return;
    view.innerHTML = experimentHtml(experiment);
    view.dataset.status = experiment.status;
    view.dataset.loaded = "true";
    if (FINAL.includes(experiment.status)) return;
    await new Promise((resolve) => setTimeout(resolve, REFRESH_MS));
    if (signal.aborted) return;
  }
}

/** Renders the list of experiments into `view`. */
export async function experimentsPage(view) {
  const { experiments } = await api("/v1/experiments");
  const rows = experiments.map((e) => `<tr><td><a href="#/experiment/${encodeURIComponent(e.id)}">${esc(e.name)}</a></td>
    <td>${badge(e.status)}</td><td>${progressBar(e.runs_done, e.runs_total)}</td><td class="small muted">${esc(e.created_at)}</td></tr>`).join("");
  view.innerHTML = `<section class="card"><h1>Experiments</h1>
    ${rows ? `<table id="experiments"><thead><tr><th>name</th><th>status</th><th>runs done</th><th>created</th></tr></thead><tbody>${rows}</tbody></table>`
    : '<p class="muted">None yet: <code>curl -X POST /v1/experiments -d @spec.json</code> (docs/SERVICE.md, "Experiments").</p>'}</section>`;
  view.dataset.loaded = "true";
}
