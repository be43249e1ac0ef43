//! Operations endpoints: liveness, readiness and Prometheus metrics. Open without a token,
//! as probes and scrapers expect.

use super::AppState;
use super::Route;
use super::error::ApiError;
use crate::metrics;
use axum::Json;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use serde_json::json;

/// The ops routes.
pub fn routes() -> Vec<Route> {
    vec![
        Route::new("/healthz", &["GET"], get(healthz)),
        Route::new("/readyz", &["GET"], get(readyz)),
        Route::new("/metrics", &["GET"], get(metrics)),
    ]
}

async fn healthz() -> Json<serde_json::Value> {
    Json(json!({"status": "ok"}))
}

async fn readyz(State(state): State<AppState>) -> Result<Json<serde_json::Value>, ApiError> {
    let not_ready = |why: String| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "not_ready", why);
    match state.store.ready().await {
        Ok(true) => Ok(Json(json!({"status": "ready"}))),
        Ok(false) => Err(not_ready("migrations are not all applied".into())),
        Err(e) => Err(not_ready(format!("database unreachable: {e}"))),
    }
}

async fn metrics(State(state): State<AppState>) -> Result<Response, ApiError> {
    let totals = state.store.totals().await?;
    let text = state.metrics.render(&totals).map_err(ApiError::internal)?;
    Ok(([(header::CONTENT_TYPE, metrics::CONTENT_TYPE)], text).into_response())
}
