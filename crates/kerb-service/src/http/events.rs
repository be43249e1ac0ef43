//! `GET /v1/jobs/{id}/events`: the job's live events as Server-Sent Events. The stream opens
//! with the current status, then carries status changes, episodes, checkpoints and
//! evaluations; it ends after a final status, and on shutdown so the server can exit.

use super::AppState;
use super::Route;
use super::error::ApiError;
use super::jobs::load_job;
use crate::scheduler::JobEvent;
use axum::extract::{Path, State};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::routing::get;
use futures::stream::{self, Stream, StreamExt};
use std::convert::Infallible;
use std::time::Duration;
use tokio_stream::wrappers::BroadcastStream;

/// The event route.
pub fn routes() -> Vec<Route> {
    vec![Route::new("/v1/jobs/{id}/events", &["GET"], get(events))]
}

fn sse_event(event: &JobEvent) -> Event {
    let data = serde_json::to_string(event).unwrap_or_else(|_| "{}".into());
    Event::default().event(event.name()).data(data)
}

async fn events(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    // Subscribe before reading the status, so no change falls between the two.
    let live = BroadcastStream::new(state.scheduler.subscribe());
    let row = load_job(&state, &id).await?;
    let status = row.status;
    let first = JobEvent::Status {
        job_id: id.clone(),
        status,
    };
    let wanted = id.clone();
    // A lagging subscriber skips what it missed; the stored rows stay complete.
    let live = Box::pin(live.filter_map(move |e| {
        let keep = e.ok().filter(|e| e.job_id() == wanted);
        async move { keep }
    }));
    // The initial status first, then live events, ending right after a final status.
    let stream = stream::unfold(
        (live, Some(first), false),
        |(mut live, first, ended)| async move {
            if ended {
                return None;
            }
            let event = match first {
                Some(event) => event,
                None => live.next().await?,
            };
            let ended = event.is_final();
            Some((event, (live, None, ended)))
        },
    )
    .map(|event| Ok(sse_event(&event)))
    .take_until(state.shutdown.clone().cancelled_owned());
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}
