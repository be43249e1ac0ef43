// The Compare page: two or more jobs' learning curves (moving averages) on one chart, and their
// settings side by side, the rows that differ marked. Without ids it offers a picker.

import { api } from "./api.js";
import { PALETTE, compareChart } from "./chart.js";
import { badge, esc, num, origin, shortId, value } from "./format.js";

const CONFIG = JSON.parse(document.getElementById("kerb-config").textContent);

async function picker(view) {
  const { jobs } = await api("/v1/jobs?kind=train&limit=100");
  const rows = jobs.map((j) => `<tr><td><input type="checkbox" value="${esc(j.id)}" aria-label="select"></td>
    <td class="mono">${esc(shortId(j.id))}</td><td>${badge(j.status)}</td><td>${origin(j)}</td>
    <td class="num">${esc(j.seed)}</td><td class="num">${j.progress.episodes_done}</td><td class="num">${num(j.best_return)}</td></tr>`).join("");
  view.innerHTML = `<section class="card"><div class="toolbar"><h1>Compare</h1>
    <span class="muted">pick two or more training jobs</span><span class="spacer"></span>
    <button class="primary" id="compare-go" disabled>Compare</button></div>
    <table><thead><tr><th></th><th>job</th><th>status</th><th>preset</th><th class="num">seed</th>
    <th class="num">episodes</th><th class="num">best</th></tr></thead><tbody>${rows}</tbody></table></section>`;
  const checked = () => [...view.querySelectorAll("tbody input:checked")].map((c) => c.value);
  const go = view.querySelector("#compare-go");
  view.querySelector("tbody").onchange = () => { go.disabled = checked().length < 2; };
  go.onclick = () => { location.hash = `#/compare/${checked().join(",")}`; };
}

/** Every key of every job's settings, in first-seen order, with whether the values differ. */
function settingRows(jobs) {
  const settings = jobs.map((j) => j.hyperparameters ?? j.evaluation ?? {});
  const keys = [...new Set(settings.flatMap(Object.keys))];
  return keys.map((key) => {
    const values = settings.map((s) => value(s[key]));
    return { key, values, differs: new Set(values).size > 1 };
  });
}

function summaryRows(jobs, returns) {
  const lastMean = (r) => {
    const tail = r.slice(-100);
    return tail.length ? tail.reduce((a, b) => a + b, 0) / tail.length : NaN;
  };
  return [
    ["status", jobs.map((j) => badge(j.status))],
    ["preset", jobs.map(origin)],
    ["seed", jobs.map((j) => esc(j.seed))],
    ["episodes", jobs.map((j) => `${j.progress.episodes_done}/${j.progress.episodes_total}`)],
    ["best return", jobs.map((j) => num(j.best_return))],
    ["mean of last 100", returns.map((r) => num(lastMean(r)))],
  ];
}

function sideBySide(jobs, returns) {
  const headers = jobs.map((j, i) => `<th><span class="swatch" style="background:${PALETTE[i % PALETTE.length]}"></span>
    <a class="mono" href="#/job/${esc(j.id)}">${esc(shortId(j.id))}</a></th>`).join("");
  const summary = summaryRows(jobs, returns).map(([k, cells]) =>
    `<tr class="summary"><th>${k}</th>${cells.map((c) => `<td>${c}</td>`).join("")}</tr>`).join("");
  const rows = settingRows(jobs);
  const settings = rows.map((r) => `<tr class="${r.differs ? "diff" : "same"}"><th>${esc(r.key)}</th>
    ${r.values.map((v) => `<td class="mono">${esc(v)}</td>`).join("")}</tr>`).join("");
  const differing = rows.filter((r) => r.differs).length;
  return { html: `<table class="compare"><thead><tr><th></th>${headers}</tr></thead><tbody>${summary}${settings}</tbody></table>`, differing };
}

/** Renders the Compare page for `ids` (comma-separated) into `view`. */
export async function comparePage(view, ids, signal) {
  const list = (ids ?? "").split(",").filter(Boolean);
  if (list.length < 2) return picker(view);
  const jobs = await Promise.all(list.map((id) => api(`/v1/jobs/${encodeURIComponent(id)}`)));
  const episodes = await Promise.all(list.map((id) => api(`/v1/jobs/${encodeURIComponent(id)}/episodes`)));
  if (signal.aborted) return;
  const returns = episodes.map((page) => page.episodes.map((e) => e.episodic_return));
  const table = sideBySide(jobs, returns);
  view.innerHTML = `<section class="card"><div class="toolbar"><h1>Compare ${jobs.length} jobs</h1>
      <span class="muted">moving average of ${CONFIG.average_window} episodes</span></div>
      <div id="compare-chart" class="chart"></div></section>
    <section class="card"><div class="toolbar"><h2>Settings</h2>
      <span class="muted" id="differing">${table.differing} differ</span><span class="spacer"></span>
      <label><input type="checkbox" id="only-diff"> only differences</label></div>${table.html}</section>`;
  const runs = jobs.map((j, i) => ({ label: `${shortId(j.id)} · ${j.request?.preset ?? "seed"} · seed ${j.seed}`, returns: returns[i] }));
  const observer = compareChart(view.querySelector("#compare-chart"), runs, CONFIG.average_window);
  signal.addEventListener("abort", () => observer.disconnect());
  view.querySelector("#only-diff").onchange = (e) => view.querySelector("table.compare").classList.toggle("only-diff", e.target.checked);
}
