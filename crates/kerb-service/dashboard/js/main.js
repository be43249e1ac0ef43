// The dashboard's entry point: a hash router (#/jobs, #/job/<id>, #/compare/<ids>, #/submit,
// #/experiments, #/experiment/<id>)
// that gives each page an AbortSignal, so leaving a page stops its stream and its timers.

import { forgetToken, token } from "./api.js";
import { comparePage } from "./compare.js";
import { experimentPage, experimentsPage } from "./experiments.js";
import { esc } from "./format.js";
import { jobPage } from "./job.js";
import { jobsPage } from "./jobs.js";
import { submitPage } from "./submit.js";

const view = document.getElementById("view");
let current = null;

function route() {
  const [path, search = ""] = location.hash.replace(/^#\/?/, "").split("?");
  const [page = "jobs", arg] = path.split("/");
  return { page: page || "jobs", arg: arg ? decodeURIComponent(arg) : null, query: new URLSearchParams(search) };
}

async function show() {
  current?.abort();
  current = new AbortController();
  const { signal } = current;
  const { page, arg, query } = route();
  for (const link of document.querySelectorAll("[data-nav]")) {
    const parent = { job: "jobs", experiment: "experiments" }[page];
    link.classList.toggle("active", link.dataset.nav === page || link.dataset.nav === parent);
  }
  delete view.dataset.loaded;
  view.dataset.page = page;
  try {
    if (page === "job" && arg) await jobPage(view, arg, signal);
    else if (page === "compare") await comparePage(view, arg, signal);
    else if (page === "submit") await submitPage(view, query);
    else if (page === "experiment" && arg) await experimentPage(view, arg, signal);
    else if (page === "experiments") await experimentsPage(view);
    else await jobsPage(view, query, signal);
  } catch (error) {
    if (!signal.aborted) view.innerHTML = `<section class="card"><p class="field-error">${esc(error.message)}</p></section>`;
  }
}

document.getElementById("forget-token").hidden = token() === null;
document.getElementById("forget-token").onclick = () => { forgetToken(); show(); };
window.addEventListener("hashchange", show);
show();
