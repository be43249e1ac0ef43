//! The HTTP layer: one `router()` per resource, merged by [`router`], with JSON errors
//! everywhere, bearer auth on `/v1`, request metrics, a timeout and a body limit; the
//! dashboard (`GET /`) is served beside the API.

pub mod csv;
pub mod dashboard;
pub mod error;
pub mod events;
pub mod experiments;
pub mod jobs;
pub mod ops;
pub mod results;

use super::artifacts::Artifacts;
use super::metrics::ServiceMetrics;
use super::scheduler::Scheduler;
use super::store::Store;
use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::MethodRouter;
use error::{ApiError, InternalCause, error_body};
use std::collections::HashSet;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::TraceLayer;

/// Largest accepted request body; submissions are small JSON objects.
pub const MAX_BODY_BYTES: usize = 64 * 1024;
/// Longest accepted request target (path and query). Beyond 64 KiB hyper itself answers 414
/// before the app sees the request; below that this limit answers with the app's JSON body.
pub const MAX_URI_BYTES: usize = 8 * 1024;

/// What every handler shares.
#[derive(Clone)]
pub struct AppState {
    /// The database.
    pub store: Store,
    /// This process's scheduler.
    pub scheduler: Arc<Scheduler>,
    /// Root of the job working directories.
    pub data_dir: Arc<PathBuf>,
    /// Where jobs' files are kept.
    pub artifacts: Artifacts,
    /// Bearer token required on `/v1`, if any.
    pub token: Option<Arc<str>>,
    /// Request metrics.
    pub metrics: Arc<ServiceMetrics>,
    /// Cancelled when the service shuts down; ends SSE streams.
    pub shutdown: CancellationToken,
    /// Request timeout.
    pub request_timeout: Duration,
}

/// One route: its path, the methods it answers, the query parameters it takes, and the
/// handlers. Kept as data so the route table can be listed (and checked against
/// `api/openapi.yaml`), and so one rule refuses every other query parameter.
pub struct Route {
    path: &'static str,
    methods: &'static [&'static str],
    query: &'static [&'static str],
    handler: MethodRouter<AppState>,
}

impl Route {
    /// A route that takes no query parameters; `methods` must name exactly the methods
    /// `handler` serves.
    pub fn new(
        path: &'static str,
        methods: &'static [&'static str],
        handler: MethodRouter<AppState>,
    ) -> Self {
        Route {
            path,
            methods,
            query: &[],
            handler,
        }
    }

    /// The route taking these query parameters (each at most once).
    pub fn with_query(self, query: &'static [&'static str]) -> Self {
        Route { query, ..self }
    }
}

fn mount(routes: Vec<Route>) -> Router<AppState> {
    routes.into_iter().fold(Router::new(), |r, route| {
        let checked = route
            .handler
            .layer(middleware::from_fn_with_state(route.query, check_query));
        r.route(route.path, checked)
    })
}

/// Refuses a query parameter the route does not take, or one given more than once, with
/// the parameter named: a typo must not silently match everything, nor a repeat silently
/// lose all but one value.
async fn check_query(
    State(allowed): State<&'static [&'static str]>,
    request: Request,
    next: Next,
) -> Response {
    match query_problem(request.uri().query().unwrap_or(""), allowed) {
        Some(problem) => problem.into_response(),
        None => next.run(request).await,
    }
}

fn query_problem(query: &str, allowed: &[&str]) -> Option<ApiError> {
    let pairs: Vec<(String, String)> = match serde_urlencoded::from_str(query) {
        Ok(pairs) => pairs,
        Err(e) => return Some(ApiError::bad_query("query", e.to_string())),
    };
    let mut seen = HashSet::new();
    pairs.iter().find_map(|(name, _)| {
        if !allowed.contains(&name.as_str()) {
            Some(ApiError::bad_query(
                name,
                format!("unknown query parameter `{name}`"),
            ))
        } else if !seen.insert(name.as_str()) {
            Some(ApiError::bad_query(
                name,
                format!("query parameter `{name}` given more than once"),
            ))
        } else {
            None
        }
    })
}

fn api_routes() -> Vec<Route> {
    [
        jobs::routes(),
        results::routes(),
        events::routes(),
        experiments::routes(),
    ]
    .into_iter()
    .flatten()
    .collect()
}

/// The routes open without a token: probes, metrics and the dashboard's page and files (the
/// page asks for the token and sends it on `/v1`).
fn open_routes() -> Vec<Route> {
    ops::routes()
        .into_iter()
        .chain(dashboard::routes())
        .collect()
}

/// Every route as (path, methods), open routes first.
pub fn route_table() -> Vec<(&'static str, &'static [&'static str])> {
    open_routes()
        .into_iter()
        .chain(api_routes())
        .map(|r| (r.path, r.methods))
        .collect()
}

/// The whole API.
pub fn router(state: AppState) -> Router {
    let v1 = mount(api_routes())
        .route_layer(middleware::from_fn_with_state(state.clone(), require_token));
    with_layers(mount(open_routes()).merge(v1), state)
}

/// A worker's endpoint: the ops routes alone (probes and metrics), everything else 404.
pub fn ops_router(state: AppState) -> Router {
    with_layers(mount(ops::routes()), state)
}

/// The JSON errors, limits, timeout, metrics and tracing every endpoint shares.
fn with_layers(routes: Router<AppState>, state: AppState) -> Router {
    routes
        .fallback(no_route)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .layer(TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            state.request_timeout,
        ))
        .layer(middleware::from_fn(json_error_bodies))
        .layer(middleware::from_fn(limit_uri))
        .layer(middleware::from_fn_with_state(state.clone(), observe))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}

async fn no_route() -> ApiError {
    ApiError::new(StatusCode::NOT_FOUND, "not_found", "no such route")
}

async fn method_not_allowed() -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        "method not allowed on this route",
    )
}

/// Refuses `/v1` requests without the configured bearer token.
async fn require_token(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let Some(expected) = &state.token else {
        return next.run(request).await;
    };
    let given = request
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    if given.is_some_and(|g| constant_time_eq(g.as_bytes(), expected.as_bytes())) {
        next.run(request).await
    } else {
        let mut response = ApiError::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "missing or wrong bearer token",
        )
        .into_response();
        response
            .headers_mut()
            .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        response
    }
}

/// Compares without an early exit, so response time does not reveal a matching prefix.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Counts and times each request by route, and logs internal errors once.
async fn observe(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let started = Instant::now();
    let method = request.method().to_string();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let response = next.run(request).await;
    if let Some(InternalCause(cause)) = response.extensions().get::<InternalCause>() {
        tracing::error!(%method, %route, error = %cause, "request failed");
    }
    state.metrics.record(
        &method,
        &route,
        response.status().as_u16(),
        started.elapsed(),
    );
    response
}

/// Refuses request targets over [`MAX_URI_BYTES`] before routing looks at them.
async fn limit_uri(request: Request, next: Next) -> Response {
    let target = request
        .uri()
        .path_and_query()
        .map_or(0, |p| p.as_str().len());
    if target > MAX_URI_BYTES {
        return ApiError::new(
            StatusCode::URI_TOO_LONG,
            "uri_too_long",
            format!("the request target is {target} bytes; at most {MAX_URI_BYTES} are accepted"),
        )
        .into_response();
    }
    next.run(request).await
}

/// Gives error responses made outside the handlers (timeouts, layers) the app's JSON body.
async fn json_error_bodies(request: Request, next: Next) -> Response {
    let response = next.run(request).await;
    let status = response.status();
    let is_json = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return response;
    }
    let code = match status {
        // The only plain-text 400 left is the path extractor's (an id that is not UTF-8).
        StatusCode::BAD_REQUEST => "invalid_path",
        StatusCode::NOT_FOUND => "not_found",
        StatusCode::METHOD_NOT_ALLOWED => "method_not_allowed",
        StatusCode::REQUEST_TIMEOUT => "request_timeout",
        StatusCode::PAYLOAD_TOO_LARGE => "payload_too_large",
        s if s.is_server_error() => "internal",
        _ => "http_error",
    };
    let message = status.canonical_reason().unwrap_or("error");
    let (mut parts, _) = response.into_parts();
    parts.headers.remove(header::CONTENT_LENGTH);
    let body = axum::Json(error_body(code, message, None));
    (parts, body).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_rule_for_query_parameters() {
        let field = |q: &str| query_problem(q, &["status", "limit"]).map(|e| e.field);
        assert_eq!(field(""), None);
        assert_eq!(field("status=queued&limit=5"), None);
        assert_eq!(field("colour=red"), Some(Some("colour".into())));
        assert_eq!(
            field("status=queued&status=running"),
            Some(Some("status".into()))
        );
        assert_eq!(field("limit=1&x"), Some(Some("x".into())));
    }

    #[test]
    fn token_comparison() {
        assert!(constant_time_eq(b"abc", b"abc"));
        assert!(!constant_time_eq(b"abc", b"abd"));
        assert!(!constant_time_eq(b"abc", b"ab"));
    }
}
