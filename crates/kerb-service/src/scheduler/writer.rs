//! The event writer: the async task that drains one job's channel, in order, into the store
//! and the broadcast channel, acknowledges each event to the job thread's
//! [`Reporter`](super::reporter::Reporter), and at the run's end settles the job's state.
//! After a resumed run's first `latest` checkpoint it also starts the housekeeping of the
//! job's abandoned epochs ([`super::housekeeping`]).

use super::Scheduler;
use super::housekeeping;
use super::job::{RunEnd, WorkerMsg, settle};
use super::paths::replay_path;
use super::running::StopReason;
use crate::artifacts::ArtifactError;
use crate::events::{CheckpointNotice, JobEvent};
use crate::jobs::EvalJobSettings;
use crate::run_files::RunFiles;
use crate::store::{Lease, StoreError};
use kerb_agent::run::events::EvaluationRecord;
use kerb_agent::run::{CheckpointKind, RunEvent};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

/// Why something a run made could not be kept: its rows in the store, or its objects in the
/// artifact store.
#[derive(Debug, thiserror::Error)]
pub enum PersistError {
    /// The store (rows).
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The artifact store (objects).
    #[error(transparent)]
    Artifacts(#[from] ArtifactError),
}

/// A failure that may pass if the operation is tried again later.
pub(super) trait Transient {
    /// Whether it is the database out of reach.
    fn is_transient(&self) -> bool;
}

impl Transient for StoreError {
    fn is_transient(&self) -> bool {
        StoreError::is_transient(self)
    }
}

impl Transient for PersistError {
    fn is_transient(&self) -> bool {
        matches!(self, PersistError::Store(e) if e.is_transient())
    }
}

/// A run event's kind, as logged: a checkpoint by its slot.
fn event_kind(event: &RunEvent) -> &'static str {
    match event {
        RunEvent::Episode(_) => "episode",
        RunEvent::Checkpoint(record) => record.kind.into(),
        RunEvent::Evaluation(_) => "evaluation",
    }
}

/// Whether an event is a `latest` checkpoint: the boundary a resumed run starts from.
fn is_latest_checkpoint(event: &RunEvent) -> bool {
    matches!(event, RunEvent::Checkpoint(record) if record.kind == CheckpointKind::Latest)
}

impl Scheduler {
    /// Drains one job's channel into the store and the broadcast, then settles its state.
    pub(super) async fn write_events(
        self: Arc<Self>,
        id: String,
        lease: Lease,
        files: Arc<RunFiles>,
        mut rx: mpsc::UnboundedReceiver<WorkerMsg>,
        eval: Option<EvalJobSettings>,
    ) {
        let mut end = Err("the job thread ended without reporting".to_string());
        let mut sweep = None;
        while let Some(msg) = rx.recv().await {
            match msg {
                WorkerMsg::Event(event, ack) => {
                    let boundary = is_latest_checkpoint(&event);
                    let stored = self.store_patiently(&id, &lease, &files, event).await;
                    if boundary && stored.is_ok() && sweep.is_none() {
                        sweep = self.sweep_older_epochs(&id, &lease);
                    }
                    let stored = stored.map_err(|e| self.stop_for(&id, e));
                    // The run may already have given up waiting; nothing is lost then.
                    let _ = ack.send(stored);
                }
                WorkerMsg::Done(result) => {
                    end = result;
                    break;
                }
            }
        }
        if let Some(sweep) = sweep {
            // The job's run ends once its housekeeping has (a worker shutting down waits).
            let _ = sweep.await;
        }
        self.finish(&id, &lease, &files, &end, eval.as_ref()).await;
        self.forget(&id);
    }

    /// Stops the local run after its event could not be stored; returns the message the
    /// run's report fails with.
    fn stop_for(&self, id: &str, error: PersistError) -> String {
        if let PersistError::Store(StoreError::LeaseLost { .. }) = error {
            tracing::warn!(job = %id, "the store refused a write: lease lost");
            self.running.stop(id, StopReason::LostLease);
        } else {
            tracing::error!(job = %id, error = %error, "storing a run event failed");
            self.running.stop(id, StopReason::Store(error.to_string()));
        }
        error.to_string()
    }

    /// Starts removing the objects of the job's epochs before this run's, now that the
    /// run's first `latest` checkpoint is recorded: from here on the job resumes from this
    /// epoch. Epoch 1 has none before it.
    fn sweep_older_epochs(&self, id: &str, lease: &Lease) -> Option<JoinHandle<()>> {
        if lease.epoch <= 1 {
            return None;
        }
        let (store, artifacts) = (self.store.clone(), self.config.artifacts.clone());
        let id = id.to_string();
        Some(tokio::spawn(async move {
            let started = std::time::Instant::now();
            match housekeeping::remove_abandoned_epochs(&store, &artifacts, &id).await {
                Ok(removed) => tracing::info!(
                    job = %id,
                    objects = removed.objects,
                    bytes = removed.bytes,
                    millis = started.elapsed().as_millis() as u64,
                    "removed the objects of abandoned epochs"
                ),
                // Nothing is lost: the objects stay until a later run's sweep or the job's
                // deletion.
                Err(e) => tracing::warn!(
                    job = %id, error = %e, "removing the objects of abandoned epochs failed"
                ),
            }
        }))
    }

    /// The run's end: stores an evaluation's summary, uploads its GIF, and leaves the job in
    /// the state [`settle`] decides (nothing, when the lease is no longer ours).
    async fn finish(
        &self,
        id: &str,
        lease: &Lease,
        files: &RunFiles,
        end: &Result<RunEnd, String>,
        eval: Option<&EvalJobSettings>,
    ) {
        let status = settle(end, self.running.reason(id).as_ref());
        if let (
            Some(settings),
            Ok(RunEnd {
                eval_summary: Some(summary),
                ..
            }),
        ) = (eval, end)
        {
            let record = EvaluationRecord {
                episode: settings.episodes,
                rules: settings.rules,
                summary: *summary,
            };
            let stored = self
                .store_patiently(id, lease, files, RunEvent::Evaluation(record))
                .await;
            if let Err(e) = stored {
                tracing::error!(job = %id, error = %e, "storing an evaluation summary failed");
            }
        }
        if let (Some(settings), Ok(_)) = (eval, end)
            && settings.record
        {
            let gif = replay_path(&self.config.data_dir, id);
            if let Err(e) = files.publish_gif(&gif).await {
                tracing::error!(job = %id, error = %e, "uploading the replay GIF failed");
            }
        }
        if let Some((status, error)) = status {
            let released = self.patiently(id, || {
                self.store.release(id, lease, status, error.as_deref())
            });
            match released.await {
                Ok(true) => self.publish_status(id, status),
                Ok(false) => tracing::warn!(job = %id, "lease lost before the job settled"),
                Err(e) => tracing::error!(job = %id, error = %e, "settling a job failed"),
            }
            tracing::info!(job = %id, %status, "job stopped");
        }
    }

    /// Stores a run event, waiting out a database that is out of reach (see
    /// [`Scheduler::patiently`]). The run waits meanwhile, holding its state, so nothing is
    /// lost; if the outage outlasts the lease, the store refuses the late write and the job
    /// resumes elsewhere from its last episode boundary.
    async fn store_patiently(
        &self,
        id: &str,
        lease: &Lease,
        files: &RunFiles,
        event: RunEvent,
    ) -> Result<(), PersistError> {
        self.patiently(id, || self.store_event(id, lease, files, event.clone()))
            .await
    }

    /// Runs a store operation for job `id`, retrying it with backoff (0.1 s doubling to
    /// 5 s) while it fails because the database is out of reach and the job's run is not
    /// being stopped.
    async fn patiently<T, E, F, Fut>(&self, id: &str, mut operation: F) -> Result<T, E>
    where
        E: Transient + std::fmt::Display,
        F: FnMut() -> Fut,
        Fut: std::future::Future<Output = Result<T, E>>,
    {
        let mut backoff = Duration::from_millis(100);
        loop {
            match operation().await {
                Err(e) if e.is_transient() && !self.running.is_stopping(id) => {
                    tracing::warn!(job = %id, error = %e, retry_in = ?backoff, "database out of reach");
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                }
                result => return result,
            }
        }
    }

    async fn store_event(
        &self,
        id: &str,
        lease: &Lease,
        files: &RunFiles,
        event: RunEvent,
    ) -> Result<(), PersistError> {
        let started = std::time::Instant::now();
        let kind = event_kind(&event);
        let live = match event {
            RunEvent::Episode(record) => {
                self.store.upsert_episode(id, lease, &record).await?;
                JobEvent::Episode {
                    job_id: id.to_string(),
                    record,
                }
            }
            RunEvent::Checkpoint(record) => {
                // The object first, then the row that points at it.
                let stored = files.publish_checkpoint(&record).await?;
                let (row, replaced) = self
                    .store
                    .record_checkpoint(id, lease, &record, &stored)
                    .await?;
                files.discard(&replaced, &stored.key).await?;
                JobEvent::Checkpoint {
                    job_id: id.to_string(),
                    record: CheckpointNotice::new(&row.id, &record),
                    checkpoint_id: row.id,
                }
            }
            RunEvent::Evaluation(record) => {
                self.store.upsert_evaluation(id, lease, &record).await?;
                JobEvent::Evaluation {
                    job_id: id.to_string(),
                    record,
                }
            }
        };
        let _ = self.events.send(live);
        tracing::debug!(job = %id, kind, micros = started.elapsed().as_micros() as u64, "run event stored");
        Ok(())
    }
}
