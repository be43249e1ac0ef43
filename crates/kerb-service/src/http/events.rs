//! `GET /v1/jobs/{id}/events`: the job's history and live events as Server-Sent Events.
//!
//! A stream first sends what is stored (episodes, evaluations, checkpoints) after the client's
//! resume point, then the current status, then live events; it ends right after a final
//! status, and on shutdown so the server can exit. Every event carries an `id` (its
//! [`EventCursor`]); a client that reconnects with `Last-Event-ID`, or asks `?since=<id>`,
//! gets exactly the events after it: nothing lost, nothing twice. A subscriber that falls
//! behind the live broadcast is refilled from the store.
//!
//! Live events come from this process's scheduler; a job that another process runs (a
//! `kerb worker`, another API replica's workers) reaches the stream through the store: every
//! [`POLL_INTERVAL`] the stream reads the rows after its cursor and the job's status, so
//! clients see the same events, by the same ids, whichever machine runs the job.

use super::AppState;
use super::Route;
use super::error::ApiError;
use super::jobs::{load_job, query_params};
use crate::events::{CheckpointNotice, EventCursor, JobEvent};
use crate::jobs::JobStatus;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::HeaderMap;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::routing::get;
use futures::stream::{self, Stream, StreamExt};
use kerb_agent::run::events::EvaluationRecord;
use std::collections::{HashMap, VecDeque};
use std::convert::Infallible;
use std::time::Duration;
use tokio_stream::wrappers::BroadcastStream;

/// The event route.
pub fn routes() -> Vec<Route> {
    vec![Route::new("/v1/jobs/{id}/events", &["GET"], get(events)).with_query(&["since"])]
}

/// Where a stream resumes: `?since=` if given (refused unless it is an event id), else the
/// `Last-Event-ID` header, else the start of the job. The header is a reconnecting client's
/// hint, sent back as it was received: one that is not an id of this server's (another
/// server's, a damaged one) cannot be followed, so the stream starts at the beginning, which
/// loses nothing.
fn resume_point(
    headers: &HeaderMap,
    query: Result<Query<HashMap<String, String>>, QueryRejection>,
) -> Result<EventCursor, ApiError> {
    let params = query_params(query)?;
    if let Some(since) = params.get("since") {
        return since.parse().map_err(|e| ApiError::bad_query("since", e));
    }
    let hinted = headers
        .get("last-event-id")
        .and_then(|value| value.to_str().ok())
        .and_then(|value| value.parse().ok());
    Ok(hinted.unwrap_or_default())
}

/// The job's stored history after `after`, in cursor order.
async fn stored_after(
    state: &AppState,
    job_id: &str,
    after: EventCursor,
) -> Result<VecDeque<JobEvent>, ApiError> {
    let job = || job_id.to_string();
    // An episode's cursor is (episode + 1).0, so those after `after` start at this number.
    let episodes = state
        .store
        .episodes_from(job_id, after.position)
        .await?
        .into_iter()
        .map(|record| JobEvent::Episode {
            job_id: job(),
            record,
        });
    let evaluations = state
        .store
        .evaluations(job_id)
        .await?
        .into_iter()
        .map(|row| JobEvent::Evaluation {
            job_id: job(),
            record: EvaluationRecord {
                episode: row.episode as u64,
                rules: row.rules,
                summary: row.summary(),
            },
        });
    let checkpoints = state
        .store
        .checkpoints(job_id)
        .await?
        .into_iter()
        .map(|row| JobEvent::Checkpoint {
            job_id: job(),
            record: CheckpointNotice::of_row(&row),
            checkpoint_id: row.id,
        });
    let mut history: Vec<JobEvent> = episodes
        .chain(evaluations)
        .chain(checkpoints)
        .filter(|e| e.cursor().is_some_and(|c| c > after))
        .collect();
    history.sort_by_key(JobEvent::cursor);
    Ok(history.into())
}

/// How often a stream reads the store for what other processes wrote.
pub const POLL_INTERVAL: Duration = Duration::from_millis(500);

/// What the stream has sent so far.
struct StreamState {
    state: AppState,
    job_id: String,
    live: BroadcastStream<JobEvent>,
    poll: tokio::time::Interval,
    backlog: VecDeque<JobEvent>,
    /// The newest history event sent (or the resume point).
    last: EventCursor,
    /// The status sent last.
    status: Option<JobStatus>,
    ended: bool,
}

impl StreamState {
    /// The next event to send: the backlog first, then live events of this job that are
    /// newer than what was sent, or what the store holds that is. A lag in the broadcast
    /// refills the backlog from the store too.
    async fn next(&mut self) -> Option<JobEvent> {
        loop {
            if let Some(event) = self.backlog.pop_front() {
                if self.is_news(&event) {
                    return Some(event);
                }
                continue;
            }
            tokio::select! {
                live = self.live.next() => match live? {
                    Ok(event) if event.job_id() == self.job_id => {
                        self.backlog.push_back(event);
                    }
                    Ok(_) => {}
                    Err(_lagged) => self.refill().await?,
                },
                _ = self.poll.tick() => self.refill().await?,
            }
        }
    }

    /// Whether `event` is something this stream has not sent: history after its cursor, or
    /// a status other than the last one sent.
    fn is_news(&self, event: &JobEvent) -> bool {
        match (event, event.cursor()) {
            (JobEvent::Status { status, .. }, _) => self.status != Some(*status),
            (_, cursor) => cursor.is_some_and(|c| c > self.last),
        }
    }

    /// Queues what the store holds after the cursor, then the job's status. `None` when the
    /// job is gone (deleted): the stream ends. The status is read first: a run stores all
    /// its history before its job is settled, so a final status read before the history
    /// means the history read after it is complete.
    async fn refill(&mut self) -> Option<()> {
        let row = self.state.store.job(&self.job_id).await.ok()??;
        let history = stored_after(&self.state, &self.job_id, self.last)
            .await
            .ok()?;
        self.backlog.extend(history);
        self.backlog.push_back(JobEvent::Status {
            job_id: self.job_id.clone(),
            status: row.status,
        });
        Some(())
    }
}

fn sse_event(event: &JobEvent, id: EventCursor) -> Event {
    let data = serde_json::to_string(event).unwrap_or_else(|_| "{}".into());
    Event::default()
        .event(event.name())
        .id(id.to_string())
        .data(data)
}

async fn events(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    query: Result<Query<HashMap<String, String>>, QueryRejection>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let after = resume_point(&headers, query)?;
    // Subscribe before reading the store, so nothing falls between the two; what both
    // deliver is sent once, by cursor.
    let live = BroadcastStream::new(state.scheduler.subscribe());
    let row = load_job(&state, &id).await?;
    let mut backlog = stored_after(&state, &id, after).await?;
    backlog.push_back(JobEvent::Status {
        job_id: id.clone(),
        status: row.status,
    });
    let shutdown = state.shutdown.clone();
    let mut poll = tokio::time::interval(POLL_INTERVAL);
    poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    poll.reset();
    let start = StreamState {
        state,
        job_id: id,
        live,
        poll,
        backlog,
        last: after,
        status: None,
        ended: false,
    };
    let stream = stream::unfold(start, |mut s| async move {
        if s.ended {
            return None;
        }
        let event = s.next().await?;
        // A status carries the id of the history it follows, so resuming from it loses nothing.
        s.last = event.cursor().map_or(s.last, |c| c.max(s.last));
        if let JobEvent::Status { status, .. } = &event {
            s.status = Some(*status);
        }
        s.ended = event.is_final();
        let sent = sse_event(&event, s.last);
        Some((Ok(sent), s))
    })
    .take_until(shutdown.cancelled_owned());
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}
