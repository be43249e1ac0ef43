// The Submit page: a form for train and eval jobs. It checks nothing itself: the body goes to
// POST /v1/jobs as typed, and the API's own error is shown next to the field it names.

import { ApiError, api } from "./api.js";
import { esc, shortId } from "./format.js";

const CONFIG = JSON.parse(document.getElementById("kerb-config").textContent);
/** The hyperparameters an eval job takes (docs/SERVICE.md). */
const EVAL_KEYS = ["max_episode_steps", "action_repeat"];

function field(name, label, input, hint = "") {
  return `<div class="field" data-field="${name}"><label for="f-${name}">${label}</label>${input}
    ${hint ? `<small class="muted">${hint}</small>` : ""}<p class="field-error"></p></div>`;
}

const text = (name, placeholder = "") =>
  `<input id="f-${name}" name="${name}" inputmode="decimal" autocomplete="off" placeholder="${esc(placeholder)}">`;

function select(name, options, selected) {
  return `<select id="f-${name}" name="${name}">${options.map(([v, label]) =>
    `<option value="${esc(v)}" ${v === selected ? "selected" : ""}>${esc(label)}</option>`).join("")}</select>`;
}

function layout(trainJobs, evalOf) {
  const presets = Object.keys(CONFIG.presets).map((p) => [p, p]);
  const sources = trainJobs.map((j) => [j.id, `${shortId(j.id)} · ${j.request?.preset ?? "seed"} seed ${j.seed} · ${j.status} · ${j.progress.episodes_done} episodes`]);
  const rules = [["", "the job's default"], ...CONFIG.rules.map((r) => [r, r])];
  return `<section class="card narrow"><h1>Submit a job</h1>
  <form id="submit-form" novalidate>
    <div class="kind-switch" role="radiogroup">
      <label><input type="radio" name="kind" value="train" ${evalOf ? "" : "checked"}> Train</label>
      <label><input type="radio" name="kind" value="eval" ${evalOf ? "checked" : ""}> Evaluate a checkpoint</label>
    </div>
    <div class="grid">
      <div class="train-only">${field("preset", "Preset", select("preset", presets, CONFIG.default_preset))}</div>
      <div class="eval-only">${field("checkpoint.job_id", "Training job", select("checkpoint.job_id", sources, evalOf))}</div>
      <div class="eval-only">${field("checkpoint.which", "Checkpoint", text("checkpoint.which", "latest"), "latest, best, or an episode number")}</div>
      <div class="eval-only">${field("ensemble", "Ensemble", text("ensemble", "none"), "further checkpoints played with it, greedy on the mean of their Q-values: comma-separated, each as the checkpoint above (of the same job) or JOB-ID:WHICH")}</div>
      ${field("seed", "Seed", text("seed", "0"))}
      ${field("episodes", "Episodes", text("episodes"))}
      <div class="eval-only">${field("rules", "Episode rules", select("rules", rules, ""))}</div>
      ${field("priority", "Priority", text("priority", "0"), "higher runs first")}
      <div class="eval-only">${field("record", "Record", '<label class="inline"><input type="checkbox" id="f-record" name="record"> keep the first episode as a GIF</label>')}</div>
    </div>
    <h2>Hyperparameter overrides</h2>
    <p class="muted small" id="override-hint"></p>
    <div id="overrides"></div>
    <datalist id="hyperparameter-keys"></datalist>
    <button type="button" id="add-override">Add override</button>
    <p class="field-error" id="form-error"></p>
    <div class="actions"><button class="primary" type="submit" id="submit-button">Submit</button></div>
  </form></section>`;
}

/** A typed value: numbers, true/false and null as JSON, anything else as a string. */
function parseValue(raw) {
  const t = raw.trim();
  if (t === "") return undefined;
  if (t === "true" || t === "false" || t === "null") return JSON.parse(t);
  return t !== "" && Number.isFinite(Number(t)) ? Number(t) : t;
}

function overrideRow() {
  return `<div class="override field" data-override><input class="key" list="hyperparameter-keys" placeholder="name" aria-label="hyperparameter">
    <input class="value" placeholder="value" aria-label="value"><button type="button" class="quiet" data-remove>remove</button>
    <p class="field-error"></p></div>`;
}

/** The ensemble field's further checkpoints: `WHICH` of the chosen job, or `JOB-ID:WHICH`. */
function ensembleOf(raw, jobId) {
  return raw.split(",").map((t) => t.trim()).filter((t) => t !== "").map((t) => {
    const colon = t.lastIndexOf(":");
    return colon < 0
      ? { job_id: jobId, which: parseValue(t) }
      : { job_id: t.slice(0, colon).trim(), which: parseValue(t.slice(colon + 1)) ?? "" };
  });
}

/** The form's state and its body. */
class SubmitForm {
  constructor(form) {
    this.form = form;
  }

  kind() {
    return this.form.elements.kind.value;
  }

  /** Shows the fields of the chosen kind, and the preset's defaults as placeholders. */
  sync() {
    const train = this.kind() === "train";
    this.form.classList.toggle("is-eval", !train);
    const defaults = CONFIG.presets[this.form.elements.preset.value] ?? {};
    const keys = train ? Object.keys(defaults) : EVAL_KEYS;
    this.form.querySelector("#hyperparameter-keys").innerHTML = keys.map((k) => `<option value="${esc(k)}">`).join("");
    this.form.elements.episodes.placeholder = train ? String(defaults.episodes ?? "") : "1";
    this.form.querySelector("#override-hint").textContent = train
      ? `Any of the preset's ${keys.length} hyperparameters; the placeholder shows the preset's value.`
      : `An eval job takes ${EVAL_KEYS.join(" and ")}.`;
    for (const row of this.form.querySelectorAll("[data-override]")) this.placeholder(row);
  }

  placeholder(row) {
    const defaults = CONFIG.presets[this.form.elements.preset.value] ?? {};
    const key = row.querySelector(".key").value.trim();
    row.querySelector(".value").placeholder = key in defaults && this.kind() === "train" ? `preset: ${defaults[key]}` : "value";
  }

  overrides() {
    const out = {};
    for (const row of this.form.querySelectorAll("[data-override]")) {
      const key = row.querySelector(".key").value.trim();
      if (key) out[key] = parseValue(row.querySelector(".value").value) ?? null;
    }
    return out;
  }

  body() {
    const get = (name) => parseValue(this.form.elements[name].value);
    const body = { kind: this.kind(), seed: get("seed"), episodes: get("episodes"), priority: get("priority") };
    if (body.kind === "train") body.preset = this.form.elements.preset.value;
    else {
      const jobId = this.form.elements["checkpoint.job_id"].value;
      body.checkpoint = { job_id: jobId, which: get("checkpoint.which") ?? "latest" };
      const ensemble = ensembleOf(this.form.elements.ensemble.value, jobId);
      if (ensemble.length) body.ensemble = ensemble;
      body.rules = get("rules");
      body.record = this.form.elements.record.checked;
    }
    const overrides = this.overrides();
    if (Object.keys(overrides).length) body.hyperparameters = overrides;
    return JSON.parse(JSON.stringify(body)); // drops the fields left empty
  }

  clearErrors() {
    for (const el of this.form.querySelectorAll(".field-error")) el.textContent = "";
    for (const el of this.form.querySelectorAll(".invalid")) el.classList.remove("invalid");
  }

  /** Puts the API's error next to the field it names (an override row for a hyperparameter). */
  showError(error) {
    const message = `${error.message} (${error.code})`;
    const rows = [...this.form.querySelectorAll("[data-override]")];
    const row = rows.find((r) => r.querySelector(".key").value.trim() === error.field);
    // A list's error names its item (`ensemble[1].which`); the list has one field.
    const fieldName = error.field?.replace(/\[\d+\].*$/, "");
    const named = fieldName && this.form.querySelector(`.field[data-field="${CSS.escape(fieldName)}"]`);
    const hyper = error.code.endsWith("_hyperparameter");
    const target = (hyper && row) || named || row;
    const slot = target ? target.querySelector(".field-error") : this.form.querySelector("#form-error");
    target?.classList.add("invalid");
    slot.textContent = message;
    (target?.querySelector("input, select") ?? null)?.focus();
  }

  async submit() {
    this.clearErrors();
    const button = this.form.querySelector("#submit-button");
    button.disabled = true;
    try {
      const job = await api("/v1/jobs", { method: "POST", body: this.body() });
      location.hash = `#/job/${job.id}`;
    } catch (error) {
      if (error instanceof ApiError) this.showError(error);
      else this.form.querySelector("#form-error").textContent = String(error);
    } finally {
      button.disabled = false;
    }
  }
}

/** Renders the Submit page into `view`; `query.eval` preselects a job to evaluate. */
export async function submitPage(view, query) {
  const { jobs } = await api("/v1/jobs?kind=train&limit=100");
  view.innerHTML = layout(jobs, query.get("eval"));
  const form = new SubmitForm(view.querySelector("#submit-form"));
  const overrides = view.querySelector("#overrides");
  form.form.onchange = (e) => (e.target.name === "kind" || e.target.name === "preset") && form.sync();
  form.form.oninput = (e) => e.target.classList.contains("key") && form.placeholder(e.target.closest("[data-override]"));
  view.querySelector("#add-override").onclick = () => {
    overrides.insertAdjacentHTML("beforeend", overrideRow());
    overrides.lastElementChild.querySelector(".key").focus();
  };
  overrides.onclick = (e) => e.target.dataset.remove !== undefined && e.target.closest("[data-override]").remove();
  form.form.onsubmit = (e) => { e.preventDefault(); form.submit(); };
  form.sync();
}
