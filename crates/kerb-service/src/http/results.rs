//! A job's results: episodes and summary (JSON or CSV), checkpoints, the learning curve and
//! the recorded replay.

use super::AppState;
use super::Route;
use super::csv;
use super::error::ApiError;
use super::jobs::{load_job, query_params};
use crate::artifacts::replay_gif_key;
use crate::store::CheckpointRow;
use axum::Json;
use axum::body::Body;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use kerb_agent::run::{CheckpointKind, EpisodeRecord, ReturnSummary};
use kerb_plot as plot;
use serde::Serialize;
use std::collections::HashMap;

/// The result routes.
pub fn routes() -> Vec<Route> {
    vec![
        Route::new("/v1/jobs/{id}/episodes", &["GET"], get(episodes)).with_query(&["format"]),
        Route::new("/v1/jobs/{id}/summary", &["GET"], get(summary)).with_query(&["format"]),
        Route::new("/v1/jobs/{id}/checkpoints", &["GET"], get(checkpoints)),
        Route::new("/v1/jobs/{id}/curve.png", &["GET"], get(curve_png)),
        Route::new("/v1/jobs/{id}/curve.svg", &["GET"], get(curve_svg)),
        Route::new("/v1/jobs/{id}/replay.gif", &["GET"], get(replay)),
        Route::new("/v1/checkpoints/{id}", &["GET"], get(download)),
    ]
}

/// Response formats of the tabular endpoints.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Format {
    Json,
    Csv,
}

/// `?format=` wins over `Accept`; JSON is the default.
fn format(
    headers: &HeaderMap,
    query: Result<Query<HashMap<String, String>>, QueryRejection>,
) -> Result<Format, ApiError> {
    let params = query_params(query)?;
    match params.get("format").map(String::as_str) {
        Some("csv") => return Ok(Format::Csv),
        Some("json") => return Ok(Format::Json),
        Some(other) => {
            return Err(ApiError::bad_query(
                "format",
                format!("unknown format `{other}`; use json or csv"),
            ));
        }
        None => {}
    }
    let accept = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    Ok(if accept.contains("text/csv") {
        Format::Csv
    } else {
        Format::Json
    })
}

/// A CSV table of `rows` as a response.
fn csv_response<T: serde::Serialize + for<'de> serde::Deserialize<'de>>(
    rows: &[T],
) -> Result<Response, ApiError> {
    let body = csv::records(rows).map_err(ApiError::internal)?;
    Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], body).into_response())
}

async fn episodes(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    query: Result<Query<HashMap<String, String>>, QueryRejection>,
) -> Result<Response, ApiError> {
    let format = format(&headers, query)?;
    load_job(&state, &id).await?;
    let rows = state.store.episodes(&id).await?;
    Ok(match format {
        Format::Json => Json(EpisodePage { episodes: rows }).into_response(),
        Format::Csv => csv_response(&rows)?,
    })
}

async fn summary(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    query: Result<Query<HashMap<String, String>>, QueryRejection>,
) -> Result<Response, ApiError> {
    let format = format(&headers, query)?;
    load_job(&state, &id).await?;
    let returns: Vec<f64> = state
        .store
        .episodes(&id)
        .await?
        .iter()
        .map(|e| e.episodic_return)
        .collect();
    let summary = ReturnSummary::of(&returns)
        .ok_or_else(|| ApiError::invalid_state("the job has no episodes yet"))?;
    Ok(match format {
        Format::Json => Json(summary).into_response(),
        Format::Csv => csv_response(&[summary])?,
    })
}

/// `GET /v1/jobs/{id}/episodes` as JSON.
#[derive(Debug, Serialize)]
struct EpisodePage {
    episodes: Vec<EpisodeRecord>,
}

/// The JSON form of a checkpoint, with where to download it.
#[derive(Debug, Serialize)]
struct CheckpointView {
    id: String,
    job_id: String,
    kind: CheckpointKind,
    episode: i64,
    global_step: i64,
    size_bytes: i64,
    eval_mean_return: Option<f64>,
    created_at: String,
    download: String,
}

/// `GET /v1/jobs/{id}/checkpoints`.
#[derive(Debug, Serialize)]
struct CheckpointList {
    checkpoints: Vec<CheckpointView>,
}

impl From<&CheckpointRow> for CheckpointView {
    fn from(row: &CheckpointRow) -> Self {
        CheckpointView {
            id: row.id.clone(),
            job_id: row.job_id.clone(),
            kind: row.kind,
            episode: row.episode,
            global_step: row.global_step,
            size_bytes: row.size_bytes,
            eval_mean_return: row.eval_mean_return,
            created_at: row.created_at.clone(),
            download: format!("/v1/checkpoints/{}", row.id),
        }
    }
}

async fn checkpoints(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<CheckpointList>, ApiError> {
    load_job(&state, &id).await?;
    let rows = state.store.checkpoints(&id).await?;
    let checkpoints = rows.iter().map(CheckpointView::from).collect();
    Ok(Json(CheckpointList { checkpoints }))
}

async fn download(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let row = state
        .store
        .checkpoint(&id)
        .await?
        .ok_or_else(|| ApiError::not_found("checkpoint", &id))?;
    let body = artifact_body(&state, &row.path)
        .await
        .ok_or_else(|| ApiError::not_found("checkpoint file", &id))?;
    let disposition = format!(
        "attachment; filename=\"{}-{}-{}.safetensors\"",
        row.job_id, row.kind, row.episode
    );
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        body,
    )
        .into_response())
}

/// A stored file (its artifact key) as a streamed response body; `None` when it cannot be
/// read.
async fn artifact_body(state: &AppState, location: &str) -> Option<Body> {
    let stream = state.artifacts.read(location).await.ok()?;
    Some(Body::from_stream(stream))
}

/// A job's learning curve: its returns and its in-training evaluations.
async fn learning_curve(state: &AppState, id: &str) -> Result<plot::LearningCurve, ApiError> {
    load_job(state, id).await?;
    let returns: Vec<f64> = state
        .store
        .episodes(id)
        .await?
        .iter()
        .map(|e| e.episodic_return)
        .collect();
    let points: Vec<plot::EvalPoint> = state
        .store
        .evaluations(id)
        .await?
        .iter()
        .map(|e| plot::EvalPoint {
            episode: e.episode as f64,
            mean: e.mean_return,
            std: e.std_return,
        })
        .collect();
    Ok(plot::LearningCurve {
        title: format!("job {id}"),
        evaluations: vec![plot::EvalSeries {
            label: "evaluation mean ± std".into(),
            points,
        }],
        ..plot::LearningCurve::new("", returns)
    })
}

async fn curve_png(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let png = learning_curve(&state, &id).await?.to_png();
    picture("image/png", png)
}

async fn curve_svg(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let svg = learning_curve(&state, &id).await?.to_svg();
    picture("image/svg+xml", svg.map(String::into_bytes))
}

/// A drawn picture as a response of `content_type`.
fn picture(
    content_type: &'static str,
    drawn: Result<Vec<u8>, plot::PlotError>,
) -> Result<Response, ApiError> {
    let bytes = drawn.map_err(ApiError::internal)?;
    Ok(([(header::CONTENT_TYPE, content_type)], bytes).into_response())
}

async fn replay(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    load_job(&state, &id).await?;
    // The job exists; what it lacks is a replay, as a job without episodes lacks a summary.
    let body = artifact_body(&state, &replay_gif_key(&id))
        .await
        .ok_or_else(|| {
            ApiError::invalid_state(
                "no replay: only finished eval jobs submitted with `record: true` have one",
            )
        })?;
    Ok(([(header::CONTENT_TYPE, "image/gif")], body).into_response())
}
