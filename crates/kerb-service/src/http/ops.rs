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
use serde::Serialize;

/// The ops routes.
pub fn routes() -> Vec<Route> {
    vec![
        Route::new("/healthz", &["GET"], get(healthz)),
        Route::new("/readyz", &["GET"], get(readyz)),
        Route::new("/metrics", &["GET"], get(metrics)),
    ]
}

/// The body of a probe that passed.
#[derive(Debug, Serialize)]
struct ProbeStatus {
    status: &'static str,
}

async fn healthz() -> Json<ProbeStatus> {
    Json(ProbeStatus { status: "ok" })
}

async fn readyz(State(state): State<AppState>) -> Result<Json<ProbeStatus>, ApiError> {
    let not_ready = |why: String| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "not_ready", why);
    match state.store.ready().await {
        Ok(true) => Ok(Json(ProbeStatus { status: "ready" })),
        Ok(false) => Err(not_ready("migrations are not all applied".into())),
        Err(e) => Err(not_ready(format!("database unreachable: {e}"))),
    }
}

async fn metrics(State(state): State<AppState>) -> Result<Response, ApiError> {
    let totals = state.store.totals().await?;
    let text = state.metrics.render(&totals).map_err(ApiError::internal)?;
    Ok(([(header::CONTENT_TYPE, metrics::CONTENT_TYPE)], text).into_response())
}
