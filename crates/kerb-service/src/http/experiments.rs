//! `/v1/experiments`: an experiment run by the service and its workers. Submitting one stores
//! its spec before anything else; then each arm's seed becomes a training job (arms that train
//! alike share one), each finished training an eval job per track set playing the arm's policy,
//! and the summary is computed from the stored episodes exactly as `kerb experiment run`
//! computes it from its files. The jobs carry submission ids derived from the experiment, so
//! advancing an experiment ([`advance`]) is idempotent: any API process may do it, any number
//! of times, after any crash, and an experiment is its row and its jobs, nothing in memory.

use super::error::{ApiError, ApiJson};
use super::jobs::{cancel_job, create_job, delete_job, policy_under, resume_job};
use super::{AppState, Route};
use crate::jobs::{JobKind, JobStatus, policy_references};
use crate::store::{ExperimentRow, JobRow};
use axum::Json;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use chrono::DateTime;
use kerb_agent::experiment::summary::RunFacts;
use kerb_agent::experiment::{
    ArmSpec, ExperimentSpec, ExperimentSummary, RunResult, SpecError, check_extension_keys,
    summarize,
};
use kerb_agent::run::eval::TrackSet;
use kerb_agent::run::{Policy, PolicyRule};
use serde::Serialize;
use serde_json::{Value, json};
use std::collections::{BTreeMap, HashMap};
use std::time::Duration;
use tokio_util::sync::CancellationToken;

/// The most runs (arms × seeds) one experiment may have.
pub const MAX_RUNS: usize = 256;
/// How often the API advances running experiments.
const ADVANCE_EVERY: Duration = Duration::from_secs(1);

/// The experiment routes.
pub fn routes() -> Vec<Route> {
    vec![
        Route::new("/v1/experiments", &["POST", "GET"], post(submit).get(list)),
        Route::new(
            "/v1/experiments/{id}",
            &["GET", "DELETE"],
            get(show).delete(remove),
        ),
        Route::new("/v1/experiments/{id}/report.md", &["GET"], get(report)),
        Route::new("/v1/experiments/{id}/cancel", &["POST"], post(cancel)),
        Route::new("/v1/experiments/{id}/resume", &["POST"], post(resume)),
    ]
}

/// The submission id of an arm's training job for a seed.
fn training_id(experiment: &str, arm: &str, seed: u64) -> String {
    format!("experiment/{experiment}/train/{arm}/seed-{seed}")
}

/// The submission id of an arm's evaluation on a track set for a seed.
fn evaluation_id(experiment: &str, arm: &str, seed: u64, set: TrackSet) -> String {
    format!("experiment/{experiment}/eval/{arm}/seed-{seed}/{set}")
}

/// Where an experiment stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ExperimentStatus {
    /// Jobs still to run.
    Running,
    /// Every run trained and evaluated.
    Succeeded,
    /// A job of it failed or was cancelled on its own (resume it, and the experiment goes on).
    Failed,
    /// Cancelled: no further job is created.
    Cancelled,
}

/// A job of an experiment, as its view names it.
#[derive(Debug, Serialize)]
struct JobRef {
    id: String,
    status: JobStatus,
}

impl From<&JobRow> for JobRef {
    fn from(row: &JobRow) -> Self {
        JobRef {
            id: row.id.clone(),
            status: row.status,
        }
    }
}

/// One arm's seed: its training job (or the shared one), policy and evaluation jobs.
#[derive(Debug, Serialize)]
struct RunView {
    arm: String,
    seed: u64,
    /// The arm whose training job this run shares, when it is not its own.
    trained_by: Option<String>,
    training: Option<JobRef>,
    /// The arm's policy, once the training has succeeded.
    policy: Option<Policy>,
    /// Per track set of the protocol, its eval job once there is one.
    evaluations: BTreeMap<TrackSet, Option<JobRef>>,
}

/// The JSON form of an experiment.
#[derive(Debug, Serialize)]
pub struct ExperimentView {
    id: String,
    name: String,
    status: ExperimentStatus,
    created_at: String,
    spec: ExperimentSpec,
    runs: Vec<RunView>,
    summary: ExperimentSummary,
}

/// One line of `GET /v1/experiments`.
#[derive(Debug, Serialize)]
struct ExperimentListing {
    id: String,
    name: String,
    status: ExperimentStatus,
    created_at: String,
    runs_done: usize,
    runs_total: usize,
}

/// What [`advance`] found of one arm's seed.
struct Run<'a> {
    arm: &'a ArmSpec,
    owner: &'a ArmSpec,
    seed: u64,
    training: Option<JobRow>,
    policy: Option<Policy>,
    evaluations: Vec<(TrackSet, Option<JobRow>)>,
}

impl Run<'_> {
    fn jobs(&self) -> impl Iterator<Item = &JobRow> {
        self.training
            .iter()
            .chain(self.evaluations.iter().filter_map(|(_, job)| job.as_ref()))
    }

    fn evaluated(&self) -> bool {
        self.evaluations.iter().all(|(_, job)| {
            job.as_ref()
                .is_some_and(|j| j.status == JobStatus::Succeeded)
        })
    }
}

fn stored_spec(row: &ExperimentRow) -> Result<ExperimentSpec, ApiError> {
    serde_json::from_str(&row.spec)
        .map_err(|e| ApiError::internal(format!("experiment {} has a bad spec: {e}", row.id)))
}

/// Where each of the experiment's runs stands, from its jobs (one indexed query), creating the jobs
/// it is ready for when `create` (a training per run that trains, an eval job per track set
/// once its training has succeeded). Policies are looked up only where an eval job is still
/// to be made, or when `policies` asks for every one.
async fn advance<'a>(
    state: &AppState,
    row: &ExperimentRow,
    spec: &'a ExperimentSpec,
    create: bool,
    policies: bool,
) -> Result<Vec<Run<'a>>, ApiError> {
    let mut jobs: HashMap<String, JobRow> = state
        .store
        .experiment_jobs(&row.id)
        .await?
        .into_iter()
        .filter_map(|job| Some((job.submission_id.clone()?, job)))
        .collect();
    let create = create && row.cancel_requested == 0;
    let mut runs = Vec::new();
    for &seed in &spec.seeds {
        for arm in &spec.arms {
            let owner = spec.training_owner(arm);
            let key = training_id(&row.id, &owner.name, seed);
            if !jobs.contains_key(&key) && create && owner.name == arm.name {
                let body = training_body(spec, arm, seed, &key);
                jobs.insert(
                    key.clone(),
                    create_job(state, &body, Some(&row.id)).await?.1,
                );
            }
            let training = jobs.get(&key).cloned();
            let keys: Vec<(TrackSet, u64, String)> = spec
                .evaluation
                .tracks
                .iter()
                .map(|t| {
                    (
                        t.set,
                        t.episodes(),
                        evaluation_id(&row.id, &arm.name, seed, t.set),
                    )
                })
                .collect();
            let missing = keys.iter().any(|(_, _, k)| !jobs.contains_key(k));
            let policy = match &training {
                Some(job) if policies || (create && missing) => {
                    arm_policy(state, spec, arm, job).await?
                }
                _ => None,
            };
            let mut evaluations = Vec::new();
            for (set, episodes, key) in keys {
                if let (false, true, Some(policy), Some(trained)) =
                    (jobs.contains_key(&key), create, &policy, &training)
                {
                    let references = policy_references(&trained.id, policy);
                    let body = json!({
                        "kind": "eval",
                        "checkpoint": references[0],
                        "ensemble": references[1..],
                        "tracks": set,
                        "episodes": episodes,
                        "rules": spec.evaluation.rules,
                        "submission_id": key,
                    });
                    jobs.insert(
                        key.clone(),
                        create_job(state, &body, Some(&row.id)).await?.1,
                    );
                }
                evaluations.push((set, jobs.get(&key).cloned()));
            }
            runs.push(Run {
                arm,
                owner,
                seed,
                training,
                policy,
                evaluations,
            });
        }
    }
    Ok(runs)
}

/// The training job of an arm's seed, as a submission body.
fn training_body(spec: &ExperimentSpec, arm: &ArmSpec, seed: u64, key: &str) -> Value {
    let mut overrides = arm.set.clone();
    if let Some(episodes) = spec.episodes {
        overrides.insert("episodes".into(), Value::from(episodes));
    }
    json!({
        "kind": "train",
        "preset": arm.preset,
        "seed": seed,
        "hyperparameters": overrides,
        "submission_id": key,
    })
}

/// The policy `arm`'s rule chooses from its seed's succeeded training job (its own, or the
/// one it shares with an arm that differs from it only in its rule).
async fn arm_policy(
    state: &AppState,
    spec: &ExperimentSpec,
    arm: &ArmSpec,
    training: &JobRow,
) -> Result<Option<Policy>, ApiError> {
    let rule = spec
        .hyperparameters(arm)
        .map_err(ApiError::internal)?
        .run
        .policy;
    policy_under(state, training, Some(rule)).await
}

/// A job that ended without succeeding: failed, or cancelled.
fn stopped(job: &JobRow) -> bool {
    matches!(job.status, JobStatus::Failed | JobStatus::Cancelled)
}

fn status(row: &ExperimentRow, spec: &ExperimentSpec, runs: &[Run<'_>]) -> ExperimentStatus {
    if row.cancel_requested != 0 {
        ExperimentStatus::Cancelled
    } else if runs.iter().flat_map(Run::jobs).any(stopped) {
        ExperimentStatus::Failed
    } else if runs.len() == spec.arms.len() * spec.all_seeds().len()
        && runs.iter().all(Run::evaluated)
    {
        ExperimentStatus::Succeeded
    } else {
        ExperimentStatus::Running
    }
}

/// Seconds between a job's start and end, when it has both.
fn job_seconds(job: &JobRow) -> f64 {
    let parse = |t: &Option<String>| {
        t.as_deref()
            .and_then(|t| DateTime::parse_from_rfc3339(t).ok())
    };
    match (parse(&job.started_at), parse(&job.finished_at)) {
        (Some(start), Some(end)) => (end - start).num_milliseconds() as f64 / 1000.0,
        _ => 0.0,
    }
}

/// The finished runs' results, from the stored episodes of their jobs.
async fn results(state: &AppState, runs: &[Run<'_>]) -> Result<Vec<RunResult>, ApiError> {
    let mut results = Vec::new();
    for run in runs.iter().filter(|r| r.evaluated()) {
        let (Some(training), Some(policy)) = (&run.training, &run.policy) else {
            continue;
        };
        let trained = state.store.episodes(&training.id).await?;
        let own = run.owner.name == run.arm.name;
        let mut wall_s = if own { job_seconds(training) } else { 0.0 };
        let mut evaluations = BTreeMap::new();
        for (set, job) in &run.evaluations {
            let Some(job) = job else { continue };
            wall_s += job_seconds(job);
            evaluations.insert(*set, state.store.episodes(&job.id).await?);
        }
        results.push(RunResult {
            arm: run.arm.name.clone(),
            run: RunFacts {
                seed: run.seed,
                trained_by: (!own).then(|| run.owner.name.clone()),
                policy: policy.clone(),
                episodes_trained: trained.len() as u64,
                decisions: trained.iter().map(|e| e.decisions).sum(),
                wall_s,
            },
            evaluations,
        });
    }
    Ok(results)
}

/// The experiments `row`'s extends, oldest first, then `row` itself, each with its spec.
async fn lineage(
    state: &AppState,
    row: &ExperimentRow,
) -> Result<Vec<(ExperimentRow, ExperimentSpec)>, ApiError> {
    let mut lineage = vec![(row.clone(), stored_spec(row)?)];
    while let Some(earlier) = lineage[0].1.extends.clone() {
        let row = load(state, &earlier).await?;
        let spec = stored_spec(&row)?;
        lineage.insert(0, (row, spec));
    }
    Ok(lineage)
}

/// Where every run an experiment reports stands, in [`ExperimentSpec::all_seeds`] order: the
/// runs of the experiments it extends (never advanced from here: each advances its own),
/// then its own, advanced as [`advance`] does when `create`.
async fn reported_runs<'a>(
    state: &AppState,
    lineage: &'a [(ExperimentRow, ExperimentSpec)],
    create: bool,
    policies: bool,
) -> Result<Vec<Run<'a>>, ApiError> {
    let mut runs = Vec::new();
    let own = lineage.len() - 1;
    for (i, (row, spec)) in lineage.iter().enumerate() {
        runs.extend(advance(state, row, spec, create && i == own, policies).await?);
    }
    Ok(runs)
}

async fn view(state: &AppState, row: &ExperimentRow) -> Result<ExperimentView, ApiError> {
    let lineage = lineage(state, row).await?;
    let spec = &lineage[lineage.len() - 1].1;
    let runs = reported_runs(state, &lineage, true, true).await?;
    let summary = summarize(spec, &results(state, &runs).await?);
    let status = status(row, spec, &runs);
    let runs = runs
        .iter()
        .map(|r| RunView {
            arm: r.arm.name.clone(),
            seed: r.seed,
            trained_by: (r.owner.name != r.arm.name).then(|| r.owner.name.clone()),
            training: r.training.as_ref().map(JobRef::from),
            policy: r.policy.clone(),
            evaluations: r
                .evaluations
                .iter()
                .map(|(set, job)| (*set, job.as_ref().map(JobRef::from)))
                .collect(),
        })
        .collect();
    Ok(ExperimentView {
        id: row.id.clone(),
        name: row.name.clone(),
        status,
        created_at: row.created_at.clone(),
        spec: spec.clone(),
        runs,
        summary,
    })
}

async fn load(state: &AppState, id: &str) -> Result<ExperimentRow, ApiError> {
    state
        .store
        .experiment(id)
        .await?
        .ok_or_else(|| ApiError::not_found("experiment", id))
}

/// The path of the first `null` in a spec body outside its arms' overrides (whose schema is
/// the hyperparameters', where null can mean "none"): the spec's own fields have no null, and
/// leaving one out asks for its default, as in job submissions.
fn first_null(value: &Value, path: &str) -> Option<String> {
    let at = |key: &str| {
        if path.is_empty() {
            key.to_string()
        } else {
            format!("{path}.{key}")
        }
    };
    match value {
        Value::Null => Some(path.to_string()),
        Value::Object(map) => map
            .iter()
            .filter(|(key, _)| !(key.as_str() == "set" && path.starts_with("arms[")))
            .find_map(|(key, v)| first_null(v, &at(key))),
        Value::Array(items) => items
            .iter()
            .enumerate()
            .find_map(|(i, v)| first_null(v, &format!("{path}[{i}]"))),
        _ => None,
    }
}

fn invalid_field(e: SpecError) -> ApiError {
    ApiError::new(
        StatusCode::UNPROCESSABLE_ENTITY,
        "invalid_field",
        e.to_string(),
    )
    .with_field(e.field.clone())
}

/// Checks a spec: the errors `kerb experiment run` gives, as 422s naming the field. A spec
/// that extends an earlier experiment (by id) is completed from that one's stored spec.
async fn parse_spec(state: &AppState, body: Value) -> Result<ExperimentSpec, ApiError> {
    if let Some(field) = first_null(&body, "") {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_field",
            "must not be null; leave it out for the default",
        )
        .with_field(field));
    }
    if let Value::Object(map) = &body {
        check_extension_keys(map.keys().map(String::as_str)).map_err(invalid_field)?;
    }
    let spec: ExperimentSpec = serde_json::from_value(body).map_err(|e| {
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_body",
            format!("not an experiment spec: {e}"),
        )
    })?;
    let spec = match &spec.extends {
        Some(earlier) => {
            let Some(row) = state.store.experiment(earlier).await? else {
                return Err(invalid_field(SpecError {
                    field: "extends".into(),
                    message: format!("no experiment {earlier}"),
                }));
            };
            spec.extend(&stored_spec(&row)?)
        }
        None => spec.validate().map(|()| spec),
    }
    .map_err(invalid_field)?;
    if let Some(at) = spec
        .arms
        .iter()
        .position(|arm| distils_elsewhere(&spec, arm))
    {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_field",
            "a distil-K arm shares the training job of an earlier arm that does not distil as it \
             does, and the service distils in the training job: put the distil-K arm first",
        )
        .with_field(format!("arms[{at}].set.policy")));
    }
    if spec.arms.len() * spec.all_seeds().len() > MAX_RUNS {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_field",
            format!(
                "at most {MAX_RUNS} runs (arms × seeds, with the seeds extended) per experiment"
            ),
        )
        .with_field("seeds"));
    }
    Ok(spec)
}

/// Whether `arm` plays a `distil-K` policy that its shared training job will not make: the
/// service distils at the end of a training job, by that job's own settings (`kerb experiment
/// run` distils a finished run on demand instead).
fn distils_elsewhere(spec: &ExperimentSpec, arm: &ArmSpec) -> bool {
    let run = |a: &ArmSpec| spec.hyperparameters(a).ok().map(|h| h.run);
    match run(arm) {
        Some(own) if matches!(own.policy, PolicyRule::Distil(_)) => run(spec.training_owner(arm))
            .is_none_or(|owner| {
                (owner.policy, owner.distil_updates) != (own.policy, own.distil_updates)
            }),
        _ => false,
    }
}

async fn submit(
    State(state): State<AppState>,
    ApiJson(body): ApiJson<Value>,
) -> Result<Response, ApiError> {
    let spec = parse_spec(&state, body).await?;
    let id = uuid::Uuid::new_v4().to_string();
    let text = serde_json::to_string(&spec).map_err(|e| ApiError::internal(e.to_string()))?;
    let row = state
        .store
        .insert_experiment(&id, &spec.name, &text)
        .await?;
    let view = view(&state, &row).await?;
    let location = format!("/v1/experiments/{id}");
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        Json(view),
    )
        .into_response())
}

async fn list(State(state): State<AppState>) -> Result<Json<Value>, ApiError> {
    let mut listings = Vec::new();
    for row in state.store.experiments().await? {
        let lineage = lineage(&state, &row).await?;
        let spec = &lineage[lineage.len() - 1].1;
        let runs = reported_runs(&state, &lineage, false, false).await?;
        listings.push(ExperimentListing {
            status: status(&row, spec, &runs),
            runs_done: runs.iter().filter(|r| r.evaluated()).count(),
            runs_total: runs.len(),
            id: row.id,
            name: row.name,
            created_at: row.created_at,
        });
    }
    Ok(Json(json!({ "experiments": listings })))
}

async fn show(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<ExperimentView>, ApiError> {
    let row = load(&state, &id).await?;
    Ok(Json(view(&state, &row).await?))
}

async fn report(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let row = load(&state, &id).await?;
    let view = view(&state, &row).await?;
    let text = kerb_agent::experiment::report::markdown(&view.summary);
    Ok((
        [(header::CONTENT_TYPE, "text/markdown; charset=utf-8")],
        text,
    )
        .into_response())
}

/// Stops an experiment: no further job is created, and its queued and running jobs are
/// cancelled (each resumes like any cancelled job; the experiment stays cancelled).
async fn cancel(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<ExperimentView>, ApiError> {
    let row = state
        .store
        .request_experiment_cancel(&id)
        .await?
        .ok_or_else(|| ApiError::not_found("experiment", &id))?;
    let spec = stored_spec(&row)?;
    for run in advance(&state, &row, &spec, false, false).await? {
        for job in run.jobs().filter(|j| !j.status.is_finished()) {
            cancel_job(&state, &job.id).await?;
        }
    }
    Ok(Json(view(&state, &row).await?))
}

/// Resumes an experiment: it makes jobs again, its cancelled and failed trainings resume from
/// their last checkpoints, and its cancelled and failed evaluations are deleted, to be made
/// again (an evaluation keeps nothing to resume from).
async fn resume(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<ExperimentView>, ApiError> {
    let row = state
        .store
        .clear_experiment_cancel(&id)
        .await?
        .ok_or_else(|| ApiError::not_found("experiment", &id))?;
    for job in state.store.experiment_jobs(&id).await? {
        if !stopped(&job) {
            continue;
        }
        if job.kind == JobKind::Train {
            resume_job(&state, &job.id).await?;
        } else {
            delete_job(&state, &job.id).await?;
        }
    }
    Ok(Json(view(&state, &row).await?))
}

/// Deletes an experiment, its jobs and their files. Refused (409 `invalid_state`) while a job
/// of it has not finished (cancel it first) and while another experiment extends it (its runs
/// are that one's too).
async fn remove(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    load(&state, &id).await?;
    for other in state.store.experiments().await? {
        if stored_spec(&other)?.extends.as_deref() == Some(id.as_str()) {
            return Err(ApiError::invalid_state(format!(
                "experiment {} extends it; delete that one first",
                other.id
            )));
        }
    }
    let unfinished = |jobs: &[JobRow]| jobs.iter().any(|j| !j.status.is_finished());
    if unfinished(&state.store.experiment_jobs(&id).await?) {
        return Err(ApiError::invalid_state(
            "a job of it has not finished; cancel the experiment first",
        ));
    }
    // Flagged first, so that no API makes a job of it while its jobs are deleted.
    state.store.request_experiment_cancel(&id).await?;
    let jobs = state.store.experiment_jobs(&id).await?;
    for job in &jobs {
        if !job.status.is_finished() {
            cancel_job(&state, &job.id).await?;
        }
    }
    for job in &jobs {
        if !delete_job(&state, &job.id).await? {
            return Err(ApiError::invalid_state(format!(
                "job {} of it started before the experiment was stopped; cancel it and try again",
                job.id
            )));
        }
    }
    state.store.delete_experiment(&id).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// Advances every running experiment every second until shutdown, so that experiments go on
/// with nobody watching. Errors are logged and tried again at the next round.
pub async fn keep_advancing(state: AppState, shutdown: CancellationToken) {
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => return,
            _ = tokio::time::sleep(ADVANCE_EVERY) => {}
        }
        if let Err(e) = advance_all(&state).await {
            let cause = e.cause.as_deref().unwrap_or(&e.message);
            tracing::warn!(error = %cause, "advancing experiments failed; trying again");
        }
    }
}

async fn advance_all(state: &AppState) -> Result<(), ApiError> {
    for row in state.store.experiments().await? {
        if row.cancel_requested == 0 {
            advance(state, &row, &stored_spec(&row)?, true, false).await?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_null_is_found_where_the_spec_has_no_null() {
        let body = json!({"name": "x", "arms": [{"name": "a", "set": {"learning_rate_final": null}}],
                          "evaluation": {"tracks": [{"set": "test", "episodes": null}]}});
        assert_eq!(
            first_null(&body, "").as_deref(),
            Some("evaluation.tracks[0].episodes")
        );
        assert_eq!(
            first_null(&json!({"decision": null}), "").as_deref(),
            Some("decision")
        );
        assert_eq!(
            first_null(&json!({"arms": [{"set": {"a": null}}]}), ""),
            None
        );
    }

    #[test]
    fn job_keys_name_the_experiment_arm_seed_and_tracks() {
        assert_eq!(training_id("e", "A", 3), "experiment/e/train/A/seed-3");
        assert_eq!(
            evaluation_id("e", "B", 3, TrackSet::Heldout),
            "experiment/e/eval/B/seed-3/heldout"
        );
    }
}
