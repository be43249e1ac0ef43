//! `/v1/jobs`: submit, list, show, cancel, resume, delete, and the all-jobs CSV.

use super::AppState;
use super::Route;
use super::csv;
use super::error::{ApiError, ApiJson};
use crate::artifacts::{eval_checkpoint_key, eval_member_key, job_prefix};
use crate::jobs::{
    CheckpointRef, CheckpointSlot, CheckpointWhich, EvalJobSettings, JobKind, JobSettings,
    JobStatus, NewJob,
};
use crate::scheduler::job_dir;
use crate::store::{Inserted, JobRow, RecentPace};
use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use kerb_agent::run::distil::student_slot;
use kerb_agent::run::policy::{PolicyMember, Validation};
use kerb_agent::run::{Policy, PolicyRule};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::{BTreeSet, HashMap};
use std::str::FromStr;

/// Episodes over which steps/s and the ETA are measured.
const PACE_WINDOW: i64 = 10;
const DEFAULT_LIMIT: i64 = 20;
const MAX_LIMIT: i64 = 100;

/// The job routes.
pub fn routes() -> Vec<Route> {
    vec![
        Route::new("/v1/jobs", &["POST", "GET"], post(submit).get(list)).with_query(LIST_QUERY),
        Route::new("/v1/jobs.csv", &["GET"], get(jobs_csv)),
        Route::new(
            "/v1/jobs/{id}",
            &["GET", "DELETE"],
            get(show).delete(remove),
        ),
        Route::new("/v1/jobs/{id}/cancel", &["POST"], post(cancel)),
        Route::new("/v1/jobs/{id}/resume", &["POST"], post(resume)),
    ]
}

/// Loads a job or answers 404.
pub async fn load_job(state: &AppState, id: &str) -> Result<JobRow, ApiError> {
    state
        .store
        .job(id)
        .await?
        .ok_or_else(|| ApiError::not_found("job", id))
}

/// The JSON form of a job.
#[derive(Debug, Serialize)]
pub struct JobView {
    id: String,
    kind: JobKind,
    status: JobStatus,
    priority: i64,
    seed: u64,
    submission_id: Option<String>,
    /// The submitted body, as sent.
    request: Value,
    /// A train job's resolved hyperparameters (null for eval jobs).
    hyperparameters: Value,
    /// An eval job's resolved settings (null for train jobs).
    evaluation: Value,
    progress: ProgressView,
    /// What a succeeded train job plays: its `policy` rule's checkpoints (null otherwise).
    policy: Option<Policy>,
    latest_return: Option<f64>,
    best_return: Option<f64>,
    attempts: i64,
    cancel_requested: bool,
    lease: LeaseView,
    error: Option<String>,
    created_at: String,
    updated_at: String,
    queued_at: String,
    started_at: Option<String>,
    finished_at: Option<String>,
}

/// How far a job has come, and its recent pace.
#[derive(Debug, Serialize)]
struct ProgressView {
    episodes_done: i64,
    episodes_total: i64,
    steps: i64,
    steps_per_second: Option<f64>,
    eta_seconds: Option<f64>,
}

/// Who holds a job's lease.
#[derive(Debug, Serialize)]
struct LeaseView {
    owner: Option<String>,
    expires_at: Option<String>,
    heartbeat_at: Option<String>,
}

/// One page of `GET /v1/jobs`.
#[derive(Debug, Serialize)]
struct JobPage {
    jobs: Vec<JobView>,
    next_cursor: Option<String>,
}

/// The JSON form of a job, with its pace over the last [`PACE_WINDOW`] episodes.
pub async fn job_view(state: &AppState, row: &JobRow) -> Result<JobView, ApiError> {
    let pace = state.store.recent_pace(&row.id, PACE_WINDOW).await?;
    let stored = |text: &str| serde_json::from_str(text).unwrap_or(Value::Null);
    let (hyperparameters, evaluation) = match row.kind {
        JobKind::Train => (stored(&row.settings), Value::Null),
        JobKind::Eval => (Value::Null, stored(&row.settings)),
    };
    Ok(JobView {
        id: row.id.clone(),
        kind: row.kind,
        status: row.status,
        priority: row.priority,
        seed: row.seed as u64,
        submission_id: row.submission_id.clone(),
        request: stored(&row.request),
        hyperparameters,
        evaluation,
        progress: progress(row, pace),
        policy: job_policy(state, row).await?,
        latest_return: row.latest_return,
        best_return: row.best_return,
        attempts: row.attempts,
        cancel_requested: row.cancel_requested != 0,
        lease: LeaseView {
            owner: row.lease_owner.clone(),
            expires_at: row.lease_expires_at.clone(),
            heartbeat_at: row.heartbeat_at.clone(),
        },
        error: row.error.clone(),
        created_at: row.created_at.clone(),
        updated_at: row.updated_at.clone(),
        queued_at: row.queued_at.clone(),
        started_at: row.started_at.clone(),
        finished_at: row.finished_at.clone(),
    })
}

/// The policy of a succeeded train job, chosen by its hyperparameters' rule from its stored
/// validations as the run itself chose it; `None` for any other job.
pub async fn job_policy(state: &AppState, row: &JobRow) -> Result<Option<Policy>, ApiError> {
    policy_under(state, row, None).await
}

/// The policy `rule` (default: the job's own) chooses for a succeeded train job from its
/// stored validations; `None` for any other job. A `distil-K` policy is the job's distilled
/// checkpoint, so only a job whose own rule it is (with the same updates) has one.
pub async fn policy_under(
    state: &AppState,
    row: &JobRow,
    rule: Option<PolicyRule>,
) -> Result<Option<Policy>, ApiError> {
    if (row.kind, row.status) != (JobKind::Train, JobStatus::Succeeded) {
        return Ok(None);
    }
    let Ok(JobSettings::Train(h)) = JobSettings::from_json(
        JobKind::Train,
        serde_json::from_str(&row.settings).unwrap_or(Value::Null),
    ) else {
        return Ok(None);
    };
    let rule = rule.unwrap_or(h.run.policy);
    let validations: Vec<Validation> = state
        .store
        .evaluations(&row.id)
        .await?
        .iter()
        .map(|e| Validation {
            episode: e.episode as u64,
            mean: e.mean_return,
        })
        .collect();
    let episodes = row.episodes_done as u64;
    let PolicyRule::Distil(teachers) = rule else {
        return Ok(rule.choose(&validations, episodes));
    };
    if rule != h.run.policy {
        return Ok(None);
    }
    let distilled = CheckpointWhich::Slot(CheckpointSlot::Distilled);
    let Some(student) = state.store.find_checkpoint(&row.id, &distilled).await? else {
        return Ok(None);
    };
    Ok(Some(Policy {
        rule,
        members: vec![PolicyMember {
            episode: student.episode as u64,
            checkpoint: student_slot(teachers, h.run.distil_updates),
            validation_mean: student.eval_mean_return,
        }],
        teachers: rule.ranked_members(&validations, episodes),
    }))
}

/// Fills in an eval submission's `policy` reference with the policy's checkpoints; a job
/// that does not exist is 404, one without a policy (not a train job, or not succeeded) 409.
async fn resolve_policy(state: &AppState, job: &mut NewJob) -> Result<(), ApiError> {
    let JobSettings::Eval(settings) = &mut job.settings else {
        return Ok(());
    };
    let Some(reference) = settings.policy.clone() else {
        return Ok(());
    };
    let source =
        state.store.job(&reference.job_id).await?.ok_or_else(|| {
            ApiError::not_found("job", &reference.job_id).with_field("policy.job_id")
        })?;
    let policy = job_policy(state, &source).await?.ok_or_else(|| {
        ApiError::new(
            StatusCode::CONFLICT,
            "policy_unavailable",
            format!(
                "job {} has no policy: only a succeeded train job has one (it is {} {})",
                source.id, source.status, source.kind
            ),
        )
        .with_field("policy.job_id")
    })?;
    settings.play_policy(&source.id, &policy);
    Ok(())
}

fn progress(row: &JobRow, pace: RecentPace) -> ProgressView {
    let remaining = (row.total_episodes - row.episodes_done).max(0) as f64;
    ProgressView {
        episodes_done: row.episodes_done,
        episodes_total: row.total_episodes,
        steps: row.global_step,
        steps_per_second: (pace.seconds > 0.0).then(|| pace.steps / pace.seconds),
        eta_seconds: (row.status == JobStatus::Running && pace.episodes > 0.0)
            .then(|| remaining * pace.seconds / pace.episodes),
    }
}

async fn submit(
    State(state): State<AppState>,
    ApiJson(body): ApiJson<Value>,
) -> Result<Response, ApiError> {
    let (status, row) = create_job(&state, &body, None).await?;
    let location = format!("/v1/jobs/{}", row.id);
    let view = job_view(&state, &row).await?;
    Ok((status, [(header::LOCATION, location)], Json(view)).into_response())
}

/// Checks a submission, stages an eval job's checkpoints, and stores the job (201), or finds
/// the job its `submission_id` already made (200), waking the scheduler for a new one. A job
/// an experiment makes names it.
pub async fn create_job(
    state: &AppState,
    body: &Value,
    experiment_id: Option<&str>,
) -> Result<(StatusCode, JobRow), ApiError> {
    let mut job = NewJob::parse(body)?;
    job.experiment_id = experiment_id.map(str::to_string);
    resolve_policy(state, &mut job).await?;
    let id = uuid::Uuid::new_v4().to_string();
    if let JobSettings::Eval(settings) = &job.settings {
        stage_checkpoints(state, &id, settings).await?;
    }
    let inserted = state.store.insert_job(&id, &job).await;
    let (status, row) = match inserted {
        Ok(Inserted::Created(row)) => (StatusCode::CREATED, row),
        Ok(Inserted::Existing(row)) => {
            discard_files(state, &id).await;
            (StatusCode::OK, row)
        }
        Ok(Inserted::Conflict(row)) => {
            discard_files(state, &id).await;
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "submission_conflict",
                format!(
                    "submission_id was used for job {} with a different body",
                    row.id
                ),
            )
            .with_field("submission_id"));
        }
        Err(e) => {
            discard_files(state, &id).await;
            return Err(e.into());
        }
    };
    if status == StatusCode::CREATED {
        state.scheduler.publish_status(&row.id, JobStatus::Queued);
        state.scheduler.wake();
    }
    Ok((status, row))
}

/// Copies the checkpoints an eval job plays (its `checkpoint`, then each of its `ensemble`)
/// into the new job's own keys, so the evaluation sees fixed files even while training
/// overwrites its `latest`. On a refusal, what was copied is removed again.
async fn stage_checkpoints(
    state: &AppState,
    eval_id: &str,
    settings: &EvalJobSettings,
) -> Result<(), ApiError> {
    let primary = (
        &settings.checkpoint,
        eval_checkpoint_key(eval_id),
        "checkpoint".to_string(),
    );
    let members = settings.ensemble.iter().enumerate().map(|(i, member)| {
        (
            member,
            eval_member_key(eval_id, i),
            format!("ensemble[{i}]"),
        )
    });
    for (reference, target, field) in std::iter::once(primary).chain(members) {
        if let Err(e) = stage_checkpoint(state, reference, &target, &field).await {
            discard_files(state, eval_id).await;
            return Err(e);
        }
    }
    Ok(())
}

/// Copies the checkpoint `reference` names to the key `target`; errors name `field` (the
/// submission's path to the reference, such as `checkpoint` or `ensemble[0]`).
async fn stage_checkpoint(
    state: &AppState,
    reference: &CheckpointRef,
    target: &str,
    field: &str,
) -> Result<(), ApiError> {
    let source = state
        .store
        .job(&reference.job_id)
        .await?
        .filter(|row| row.kind == JobKind::Train)
        .ok_or_else(|| {
            ApiError::not_found("training job", &reference.job_id)
                .with_field(format!("{field}.job_id"))
        })?;
    let unavailable = |message: String| {
        ApiError::new(StatusCode::CONFLICT, "checkpoint_unavailable", message)
            .with_field(format!("{field}.which"))
    };
    let checkpoint = state
        .store
        .find_checkpoint(&source.id, &reference.which)
        .await?
        .ok_or_else(|| unavailable(format!("job {} has no such checkpoint", source.id)))?;
    let copied = state.artifacts.copy(&checkpoint.path, target).await;
    copied.map_err(|e| unavailable(format!("checkpoint file could not be read: {e}")))
}

/// Deletes a job's artifacts and this machine's working directory of it. Other machines'
/// working directories are theirs to clean: each is replaced whenever a job is claimed there.
async fn discard_files(state: &AppState, id: &str) {
    if let Err(e) = state.artifacts.delete_prefix(&job_prefix(id)).await {
        tracing::warn!(job = %id, error = %e, "could not remove the job's artifacts");
    }
    let dir = job_dir(&state.data_dir, id);
    match tokio::fs::remove_dir_all(&dir).await {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => tracing::warn!(dir = %dir.display(), error = %e, "could not remove job files"),
    }
}

/// The query parameters of `GET /v1/jobs`.
const LIST_QUERY: &[&str] = &["status", "kind", "limit", "cursor"];

/// Query parameters by name (the route layer has already refused unknown and repeated ones).
pub fn query_params(
    query: Result<Query<HashMap<String, String>>, QueryRejection>,
) -> Result<HashMap<String, String>, ApiError> {
    let Query(params) = query.map_err(|e| ApiError::bad_query("query", e.body_text()))?;
    Ok(params)
}

/// The query parameter `name` parsed as one of a named enum's values, when it is given.
fn parse_query<T: FromStr>(
    params: &HashMap<String, String>,
    name: &str,
) -> Result<Option<T>, ApiError> {
    params
        .get(name)
        .map(|value| {
            value
                .parse()
                .map_err(|_| ApiError::bad_query(name, format!("unknown {name} `{value}`")))
        })
        .transpose()
}

async fn list(
    State(state): State<AppState>,
    query: Result<Query<HashMap<String, String>>, QueryRejection>,
) -> Result<Json<JobPage>, ApiError> {
    let params = query_params(query)?;
    let status: Option<JobStatus> = parse_query(&params, "status")?;
    let kind: Option<JobKind> = parse_query(&params, "kind")?;
    let limit = match params.get("limit") {
        None => DEFAULT_LIMIT,
        Some(l) => l
            .parse::<i64>()
            .ok()
            .filter(|l| (1..=MAX_LIMIT).contains(l))
            .ok_or_else(|| {
                ApiError::bad_query("limit", format!("limit must be 1..={MAX_LIMIT}"))
            })?,
    };
    let cursor = params.get("cursor").map(String::as_str);
    let rows = state
        .store
        .list_jobs(status, kind, limit + 1, cursor)
        .await?
        .ok_or_else(|| {
            // As a path naming no job is a 404 (and Stripe answers an unknown
            // `starting_after` so): the query is well formed, its job is not there.
            ApiError::new(
                StatusCode::NOT_FOUND,
                "not_found",
                "the cursor names no job",
            )
            .with_field("cursor")
        })?;
    let has_more = rows.len() as i64 > limit;
    let page = &rows[..rows.len().min(limit as usize)];
    let mut jobs = Vec::with_capacity(page.len());
    for row in page {
        jobs.push(job_view(&state, row).await?);
    }
    let next_cursor = has_more
        .then(|| page.last().map(|r| r.id.clone()))
        .flatten();
    Ok(Json(JobPage { jobs, next_cursor }))
}

async fn show(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    let row = load_job(&state, &id).await?;
    Ok(Json(job_view(&state, &row).await?))
}

async fn cancel(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    let Some(row) = cancel_job(&state, &id).await? else {
        let row = load_job(&state, &id).await?;
        return Err(ApiError::invalid_state(format!(
            "job is {}; only queued or running jobs cancel",
            row.status
        )));
    };
    Ok(Json(job_view(&state, &row).await?))
}

/// Cancels a queued job at once, or asks a running one to stop (here, or on whichever worker
/// runs it); `None` when the job is finished or unknown.
pub async fn cancel_job(state: &AppState, id: &str) -> Result<Option<JobRow>, ApiError> {
    let Some(row) = state.store.request_cancel(id).await? else {
        return Ok(None);
    };
    match row.status {
        JobStatus::Running => state.scheduler.cancel_local(id),
        status => state.scheduler.publish_status(id, status),
    }
    Ok(Some(row))
}

/// Puts a cancelled or failed training job back in the queue, to resume from its last
/// checkpoint; `None` when the job is not one.
pub async fn resume_job(state: &AppState, id: &str) -> Result<Option<JobRow>, ApiError> {
    let Some(row) = state.store.resume(id).await? else {
        return Ok(None);
    };
    state.scheduler.publish_status(id, JobStatus::Queued);
    state.scheduler.wake();
    Ok(Some(row))
}

/// Deletes a finished job with its files; false when the job has not finished (or is gone).
pub async fn delete_job(state: &AppState, id: &str) -> Result<bool, ApiError> {
    if !state.store.delete_finished(id).await? {
        return Ok(false);
    }
    discard_files(state, id).await;
    Ok(true)
}

async fn resume(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    let Some(row) = resume_job(&state, &id).await? else {
        let row = load_job(&state, &id).await?;
        return Err(ApiError::invalid_state(format!(
            "job is a {} job in state {}; only cancelled or failed training jobs resume",
            row.kind, row.status
        )));
    };
    Ok(Json(job_view(&state, &row).await?))
}

async fn remove(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    if !delete_job(&state, &id).await? {
        let row = load_job(&state, &id).await?;
        return Err(ApiError::invalid_state(format!(
            "job is {}; only finished jobs can be deleted",
            row.status
        )));
    }
    Ok(StatusCode::NO_CONTENT)
}

/// The fixed columns of `/v1/jobs.csv`, in order; each train job's hyperparameters follow.
#[derive(Serialize, Deserialize)]
struct JobCsvRow {
    id: String,
    kind: JobKind,
    status: JobStatus,
    priority: i64,
    seed: u64,
    episodes_done: i64,
    total_episodes: i64,
    global_step: i64,
    latest_return: Option<f64>,
    best_return: Option<f64>,
    created_at: String,
    finished_at: Option<String>,
}

impl From<&JobRow> for JobCsvRow {
    fn from(row: &JobRow) -> Self {
        JobCsvRow {
            id: row.id.clone(),
            kind: row.kind,
            status: row.status,
            priority: row.priority,
            seed: row.seed as u64,
            episodes_done: row.episodes_done,
            total_episodes: row.total_episodes,
            global_step: row.global_step,
            latest_return: row.latest_return,
            best_return: row.best_return,
            created_at: row.created_at.clone(),
            finished_at: row.finished_at.clone(),
        }
    }
}

async fn jobs_csv(State(state): State<AppState>) -> Result<Response, ApiError> {
    let rows = state.store.all_jobs().await?;
    let hyperparameters: Vec<Value> = rows
        .iter()
        .map(|r| match r.kind {
            JobKind::Train => serde_json::from_str(&r.settings).unwrap_or(Value::Null),
            JobKind::Eval => Value::Null,
        })
        .collect();
    let keys: BTreeSet<&str> = hyperparameters
        .iter()
        .filter_map(Value::as_object)
        .flat_map(|m| m.keys().map(String::as_str))
        .collect();
    let fixed_columns = csv::struct_fields::<JobCsvRow>();
    let fixed: Vec<Value> = rows
        .iter()
        .map(|row| serde_json::to_value(JobCsvRow::from(row)))
        .collect::<Result<_, _>>()
        .map_err(ApiError::internal)?;
    let cells = fixed.iter().zip(&hyperparameters).map(|(job, hp)| {
        let job_cells = fixed_columns.iter().map(|c| &job[*c]);
        let hp_cells = keys.iter().map(|k| hp.get(*k).unwrap_or(&Value::Null));
        job_cells.chain(hp_cells).collect()
    });
    let header = fixed_columns.iter().copied().chain(keys.iter().copied());
    let body = csv::value_table(header, cells).map_err(ApiError::internal)?;
    Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], body).into_response())
}
