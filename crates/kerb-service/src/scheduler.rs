//! The scheduler: claims queued jobs with a lease, runs each on its own OS thread, keeps the
//! lease alive with heartbeats, and turns the run's events into stored rows and live events.
//!
//! Sync and async meet at one channel per job: the run's observer sends every [`RunEvent`]
//! into it, and an async writer task drains it, in order, into the store and the broadcast
//! channel. The observer runs one event ahead of the writer ([`Pace::OneBehind`]): a report
//! first waits until the previous event is stored, then hands over its own and returns, so
//! the writer uploads a boundary's checkpoint while the run plays the next episode. That is
//! safe because a run resumes from the store's latest checkpoint row, never from its local
//! files, and the writer stores in order: a checkpoint row exists only once every episode
//! before it is committed, a kill -9 at any moment loses no episode, and an episode replayed
//! after a crash overwrites its row. A local file is never rewritten while the writer may
//! still read it: the next write of the same file comes after a later report, which waited.
//! A run resumed from a row written before artifacts (its files only on this disk) waits for
//! each of its own events instead ([`Pace::Lockstep`]). The lease (owner, expiry, heartbeat, attempts, cancel flag) lives in
//! the `jobs` row, so a job whose worker died is found by its expired lease and resumed from
//! its latest checkpoint.

use super::artifacts::{ArtifactError, Artifacts};
use super::events::{CheckpointNotice, JobEvent};
use super::jobs::CheckpointSlot;
use super::jobs::{CheckpointWhich, EvalJobSettings, JobSettings, JobStatus};
use super::run_files::{Restored, RunFiles};
use super::store::{JobRow, Lease, Store, StoreError};
use kerb_agent::run::events::EvaluationRecord;
use kerb_agent::run::{
    self, CancelToken, EvalOutcome, EvalRequest, ReturnSummary, RunEvent, RunObserver,
    TrainOutcome, TrainRequest,
};
use serde_json::Value;
use std::collections::HashMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{broadcast, mpsc, oneshot, watch};
use tokio_util::sync::CancellationToken;

/// Runs the RL core for the scheduler; the seam where tests can drive a job step by step.
pub trait JobRunner: Send + Sync + 'static {
    /// Trains (see [`run::train`]).
    fn train(
        &self,
        request: &TrainRequest,
        observer: &mut dyn RunObserver,
        cancel: &CancelToken,
    ) -> anyhow::Result<TrainOutcome>;

    /// Evaluates (see [`run::evaluate`]).
    fn evaluate(
        &self,
        request: &EvalRequest,
        observer: &mut dyn RunObserver,
        cancel: &CancelToken,
    ) -> anyhow::Result<EvalOutcome>;
}

/// The real runner: kerb's training and evaluation loops.
#[derive(Clone, Copy, Debug, Default)]
pub struct CoreRunner;

impl JobRunner for CoreRunner {
    fn train(
        &self,
        request: &TrainRequest,
        observer: &mut dyn RunObserver,
        cancel: &CancelToken,
    ) -> anyhow::Result<TrainOutcome> {
        run::train(request, observer, cancel)
    }

    fn evaluate(
        &self,
        request: &EvalRequest,
        observer: &mut dyn RunObserver,
        cancel: &CancelToken,
    ) -> anyhow::Result<EvalOutcome> {
        run::evaluate(request, observer, cancel)
    }
}

/// How the scheduler runs.
#[derive(Clone, Debug)]
pub struct SchedulerConfig {
    /// Jobs at once.
    pub workers: usize,
    /// Threads each job's run uses (speed only).
    pub job_threads: usize,
    /// Lease length.
    pub lease: Duration,
    /// Tick period.
    pub tick: Duration,
    /// Root of the per-job working directories.
    pub data_dir: PathBuf,
    /// Where every job's files are kept for good.
    pub artifacts: Artifacts,
}

/// Why a run event could not be stored.
#[derive(Debug, thiserror::Error)]
enum EventError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Artifacts(#[from] ArtifactError),
}

/// A failure that may pass if the operation is tried again later.
trait Transient {
    /// Whether it is the database out of reach.
    fn is_transient(&self) -> bool;
}

impl Transient for StoreError {
    fn is_transient(&self) -> bool {
        StoreError::is_transient(self)
    }
}

impl Transient for EventError {
    fn is_transient(&self) -> bool {
        matches!(self, EventError::Store(e) if e.is_transient())
    }
}

/// Why a local run was asked to stop; decides the state it is left in.
#[derive(Clone, Debug, PartialEq)]
enum StopReason {
    /// A client cancelled it: `cancelled`.
    User,
    /// The service is shutting down: back to `queued`, to resume later.
    Shutdown,
    /// Another worker holds the lease now: leave the row alone.
    LostLease,
    /// Its events could not be stored: `failed`.
    Store(String),
}

struct RunningJob {
    lease: Lease,
    cancel: CancelToken,
    reason: Arc<Mutex<Option<StopReason>>>,
}

impl RunningJob {
    /// Records the first reason only: a user's cancel wins over a later shutdown.
    fn stop(&self, reason: StopReason) {
        if let Ok(mut slot) = self.reason.lock()
            && slot.is_none()
        {
            *slot = Some(reason);
        }
        self.cancel.cancel();
    }

    fn reason(&self) -> Option<StopReason> {
        self.reason.lock().ok().and_then(|r| r.clone())
    }
}

/// What the job thread sends.
enum WorkerMsg {
    /// An event, and where to say that it is stored (or why it is not).
    Event(RunEvent, oneshot::Sender<Result<(), String>>),
    Done(Result<RunEnd, String>),
}

/// How a run returned.
struct RunEnd {
    cancelled: bool,
    eval_summary: Option<ReturnSummary>,
}

/// What a claimed job will run.
enum Plan {
    Train(TrainRequest),
    Eval(EvalRequest, EvalJobSettings),
}

/// The directory holding a job's files.
pub fn job_dir(data_dir: &Path, job_id: &str) -> PathBuf {
    data_dir.join("jobs").join(job_id)
}

/// Where an eval job keeps its own copy of the checkpoint it evaluates.
pub fn eval_checkpoint_path(data_dir: &Path, job_id: &str) -> PathBuf {
    job_dir(data_dir, job_id).join("checkpoint.safetensors")
}

/// Where an eval job keeps its own copy of its ensemble's further checkpoint `index`.
pub fn eval_member_path(data_dir: &Path, job_id: &str, index: usize) -> PathBuf {
    job_dir(data_dir, job_id)
        .join("ensemble")
        .join(format!("{index}.safetensors"))
}

/// Where a recorded eval job keeps its first episode.
pub fn replay_path(data_dir: &Path, job_id: &str) -> PathBuf {
    job_dir(data_dir, job_id).join("replay.gif")
}

/// The job scheduler of one worker process.
pub struct Scheduler {
    store: Store,
    runner: Arc<dyn JobRunner>,
    config: SchedulerConfig,
    owner: String,
    events: broadcast::Sender<JobEvent>,
    running: Mutex<HashMap<String, RunningJob>>,
    running_count: watch::Sender<usize>,
    wake: tokio::sync::Notify,
}

impl Scheduler {
    /// A scheduler with a fresh worker identity.
    pub fn new(store: Store, runner: Arc<dyn JobRunner>, config: SchedulerConfig) -> Arc<Self> {
        let owner = format!(
            "worker-{}-{}",
            std::process::id(),
            uuid::Uuid::new_v4().simple()
        );
        Arc::new(Scheduler {
            store,
            runner,
            config,
            owner,
            events: broadcast::channel(1024).0,
            running: Mutex::new(HashMap::new()),
            running_count: watch::channel(0).0,
            wake: tokio::sync::Notify::new(),
        })
    }

    /// This worker's lease owner name.
    pub fn owner(&self) -> &str {
        &self.owner
    }

    /// Live job events.
    pub fn subscribe(&self) -> broadcast::Receiver<JobEvent> {
        self.events.subscribe()
    }

    /// Jobs running in this process.
    pub fn running_jobs(&self) -> Vec<String> {
        self.running
            .lock()
            .map(|r| r.keys().cloned().collect())
            .unwrap_or_default()
    }

    /// The jobs running here with the leases they run under.
    fn running_leases(&self) -> Vec<(String, Lease)> {
        self.running
            .lock()
            .map(|r| {
                r.iter()
                    .map(|(id, j)| (id.clone(), j.lease.clone()))
                    .collect()
            })
            .unwrap_or_default()
    }

    /// Asks the loop to look at the queue now rather than at the next tick.
    pub fn wake(&self) {
        self.wake.notify_one();
    }

    /// Publishes a state change made outside a run (cancel of a queued job, resume).
    pub fn publish_status(&self, job_id: &str, status: JobStatus) {
        let _ = self.events.send(JobEvent::Status {
            job_id: job_id.to_string(),
            status,
        });
    }

    /// Stops a job running here at its next step boundary, as cancelled.
    pub fn cancel_local(&self, job_id: &str) {
        if let Ok(running) = self.running.lock()
            && let Some(job) = running.get(job_id)
        {
            job.stop(StopReason::User);
        }
    }

    /// Runs until `shutdown`, then stops every local run (they go back to the queue, to resume
    /// from their last episode boundary) and waits for their threads to end.
    pub async fn run(self: Arc<Self>, shutdown: CancellationToken) {
        self.log_errors("reclaiming expired leases", self.reclaim().await);
        let mut ticks = tokio::time::interval(self.config.tick);
        ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = shutdown.cancelled() => break,
                _ = ticks.tick() => {}
                _ = self.wake.notified() => {}
            }
            let result = self.tick().await;
            self.log_errors("scheduler tick", result);
        }
        self.stop_all().await;
    }

    /// One round: heartbeats, cancel requests, expired leases, then claims up to the limit.
    /// Returns the ids it started.
    pub async fn tick(self: &Arc<Self>) -> Result<Vec<String>, StoreError> {
        self.heartbeat().await?;
        for id in self.store.cancel_requests(&self.owner).await? {
            self.cancel_local(&id);
        }
        self.reclaim().await?;
        let mut started = Vec::new();
        while self.running_jobs().len() < self.config.workers {
            let Some(row) = self
                .store
                .claim_next(&self.owner, self.config.lease)
                .await?
            else {
                break;
            };
            let id = row.id.clone();
            if !self.start(row).await {
                break;
            }
            started.push(id);
        }
        Ok(started)
    }

    /// Waits until no job runs in this process.
    pub async fn wait_idle(&self) {
        let mut rx = self.running_count.subscribe();
        let _ = rx.wait_for(|n| *n == 0).await;
    }

    /// Stops every local run and waits for them, heartbeating meanwhile: a run may take a
    /// while to reach a step boundary, and its lease must outlast it so that it can hand the
    /// job back to the queue itself.
    async fn stop_all(&self) {
        if let Ok(running) = self.running.lock() {
            for job in running.values() {
                job.stop(StopReason::Shutdown);
            }
        }
        let idle = self.wait_idle();
        tokio::pin!(idle);
        let mut ticks = tokio::time::interval(self.config.tick);
        loop {
            tokio::select! {
                _ = &mut idle => break,
                _ = ticks.tick() => {
                    let beat = self.heartbeat().await;
                    self.log_errors("heartbeat while stopping", beat);
                }
            }
        }
    }

    async fn reclaim(&self) -> Result<(), StoreError> {
        for id in self.store.reclaim_expired().await? {
            tracing::warn!(job = %id, "lease expired; job re-queued");
            self.publish_status(&id, JobStatus::Queued);
        }
        Ok(())
    }

    async fn heartbeat(&self) -> Result<(), StoreError> {
        for (id, lease) in self.running_leases() {
            if !self.store.heartbeat(&id, &lease, self.config.lease).await? {
                tracing::warn!(job = %id, "lease lost; stopping the local run");
                self.stop_local(&id, StopReason::LostLease);
            }
        }
        Ok(())
    }

    fn log_errors(&self, what: &str, result: Result<impl Sized, StoreError>) {
        if let Err(e) = result {
            tracing::error!(error = %e, "{what} failed");
        }
    }

    fn plan(&self, row: &JobRow) -> Result<Plan, String> {
        let settings: Value = serde_json::from_str(&row.settings).map_err(|e| e.to_string())?;
        let dir = job_dir(&self.config.data_dir, &row.id);
        match JobSettings::from_json(row.kind, settings).map_err(|e| e.to_string())? {
            JobSettings::Train(hyperparameters) => Ok(Plan::Train(TrainRequest {
                hyperparameters: *hyperparameters,
                seed: row.seed as u64,
                out_dir: dir,
                // Always resume: a job that never checkpointed simply starts fresh.
                resume: true,
                threads: self.config.job_threads,
            })),
            JobSettings::Eval(settings) => Ok(Plan::Eval(
                EvalRequest {
                    checkpoint: eval_checkpoint_path(&self.config.data_dir, &row.id),
                    ensemble: (0..settings.ensemble.len())
                        .map(|index| eval_member_path(&self.config.data_dir, &row.id, index))
                        .collect(),
                    episodes: settings.episodes,
                    seed: settings.seed,
                    rules: settings.rules,
                    action_repeat: settings.action_repeat,
                    max_episode_steps: settings.max_episode_steps,
                    domain_randomize: settings.domain_randomize,
                    record_gif: settings
                        .record
                        .then(|| replay_path(&self.config.data_dir, &row.id)),
                    threads: self.config.job_threads,
                },
                settings,
            )),
        }
    }

    /// Starts a claimed job on its own thread. False when an earlier run of the same job is
    /// still stopping here (its lease was lost and the job came back): the job goes back to
    /// the queue, for a later round, rather than two runs sharing one directory.
    async fn start(self: &Arc<Self>, row: JobRow) -> bool {
        let id = row.id.clone();
        let lease = Lease {
            owner: self.owner.clone(),
            epoch: row.lease_epoch,
        };
        if self.running_jobs().contains(&id) {
            tracing::warn!(job = %id, "an earlier run of the job is still stopping; re-queued");
            let released = self
                .store
                .release(&id, &lease, JobStatus::Queued, None)
                .await;
            self.log_errors("re-queueing a job", released);
            return false;
        }
        let plan = match self.plan(&row) {
            Ok(plan) => plan,
            Err(message) => {
                self.fail_unstarted(&id, &lease, &message).await;
                return true;
            }
        };
        let files = Arc::new(RunFiles::new(
            self.config.artifacts.clone(),
            &self.config.data_dir,
            &id,
            row.lease_epoch,
        ));
        let pace = match self.restore_files(&id, &plan, &files).await {
            Ok(pace) => pace,
            Err(message) => {
                self.fail_unstarted(&id, &lease, &message).await;
                return true;
            }
        };
        let eval_settings = match &plan {
            Plan::Eval(_, settings) => Some(settings.clone()),
            Plan::Train(_) => None,
        };
        let job = RunningJob {
            lease: lease.clone(),
            cancel: CancelToken::new(),
            reason: Arc::new(Mutex::new(None)),
        };
        let cancel = job.cancel.clone();
        if row.cancel_requested != 0 {
            job.stop(StopReason::User);
        }
        if let Ok(mut running) = self.running.lock() {
            running.insert(id.clone(), job);
        }
        self.running_count.send_replace(self.running_jobs().len());
        self.publish_status(&id, JobStatus::Running);
        let (tx, rx) = mpsc::unbounded_channel();
        let runner = Arc::clone(&self.runner);
        let spawned = std::thread::Builder::new()
            .name(format!("job-{}", &id[..id.len().min(8)]))
            .spawn(move || execute(runner.as_ref(), plan, &cancel, tx, pace));
        if let Err(e) = spawned {
            self.forget(&id);
            let message = format!("could not start a job thread: {e}");
            self.fail_unstarted(&id, &lease, &message).await;
            return true;
        }
        tokio::spawn(Arc::clone(self).write_events(id, lease, files, rx, eval_settings));
        true
    }

    /// Fetches what a run starts from into its working directory; says how the run may pace
    /// its reports.
    async fn restore_files(&self, id: &str, plan: &Plan, files: &RunFiles) -> Result<Pace, String> {
        let restored = match plan {
            Plan::Train(_) => {
                let latest = CheckpointWhich::Slot(CheckpointSlot::Latest);
                let row = self
                    .store
                    .find_checkpoint(id, &latest)
                    .await
                    .map_err(|e| e.to_string())?;
                files.restore_training(row.as_ref()).await
            }
            Plan::Eval(request, _) => files
                .restore_evaluation(request)
                .await
                .map(|()| Restored::FromStore),
        };
        match restored {
            Ok(Restored::FromStore) => Ok(Pace::OneBehind),
            Ok(Restored::LocalOnly) => Ok(Pace::Lockstep),
            Err(e) => Err(format!("could not fetch the job's files: {e}")),
        }
    }

    async fn fail_unstarted(&self, id: &str, lease: &Lease, message: &str) {
        tracing::error!(job = %id, error = %message, "job could not start");
        let released = self
            .store
            .release(id, lease, JobStatus::Failed, Some(message))
            .await;
        self.log_errors("failing a job", released);
        self.publish_status(id, JobStatus::Failed);
    }

    /// Drops a finished run and wakes the loop, so a queued job takes the freed slot now
    /// rather than at the next tick.
    fn forget(&self, id: &str) -> Option<RunningJob> {
        let job = self.running.lock().ok().and_then(|mut r| r.remove(id));
        self.running_count.send_replace(self.running_jobs().len());
        self.wake();
        job
    }

    /// Drains one job's channel into the store and the broadcast, then settles its state.
    async fn write_events(
        self: Arc<Self>,
        id: String,
        lease: Lease,
        files: Arc<RunFiles>,
        mut rx: mpsc::UnboundedReceiver<WorkerMsg>,
        eval: Option<EvalJobSettings>,
    ) {
        let mut end = Err("the job thread ended without reporting".to_string());
        while let Some(msg) = rx.recv().await {
            match msg {
                WorkerMsg::Event(event, ack) => {
                    let stored = self.store_patiently(&id, &lease, &files, event).await;
                    let stored = stored.map_err(|e| {
                        if let EventError::Store(StoreError::LeaseLost { .. }) = e {
                            tracing::warn!(job = %id, "the store refused a write: lease lost");
                            self.stop_local(&id, StopReason::LostLease);
                        } else {
                            tracing::error!(job = %id, error = %e, "storing a run event failed");
                            self.stop_local(&id, StopReason::Store(e.to_string()));
                        }
                        e.to_string()
                    });
                    // The run may already have given up waiting; nothing is lost then.
                    let _ = ack.send(stored);
                }
                WorkerMsg::Done(result) => {
                    end = result;
                    break;
                }
            }
        }
        let reason = self
            .running
            .lock()
            .ok()
            .and_then(|r| r.get(&id).and_then(|j| j.reason()));
        let status = settle(&end, reason.as_ref());
        if let (
            Some(settings),
            Ok(RunEnd {
                eval_summary: Some(summary),
                ..
            }),
        ) = (&eval, &end)
        {
            let record = EvaluationRecord {
                episode: settings.episodes,
                rules: settings.rules,
                summary: *summary,
            };
            let stored = self
                .store_patiently(&id, &lease, &files, RunEvent::Evaluation(record))
                .await;
            if let Err(e) = stored {
                tracing::error!(job = %id, error = %e, "storing an evaluation summary failed");
            }
        }
        if let (Some(settings), Ok(_)) = (&eval, &end)
            && settings.record
        {
            let gif = replay_path(&self.config.data_dir, &id);
            if let Err(e) = files.publish_gif(&gif).await {
                tracing::error!(job = %id, error = %e, "uploading the replay GIF failed");
            }
        }
        if let Some((status, error)) = status {
            let released = self.patiently(&id, || {
                self.store.release(&id, &lease, status, error.as_deref())
            });
            match released.await {
                Ok(true) => self.publish_status(&id, status),
                Ok(false) => tracing::warn!(job = %id, "lease lost before the job settled"),
                Err(e) => tracing::error!(job = %id, error = %e, "settling a job failed"),
            }
            tracing::info!(job = %id, %status, "job stopped");
        }
        self.forget(&id);
    }

    fn stop_local(&self, id: &str, reason: StopReason) {
        if let Ok(running) = self.running.lock()
            && let Some(job) = running.get(id)
        {
            job.stop(reason);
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
    ) -> Result<(), EventError> {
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
                Err(e) if e.is_transient() && !self.is_stopping(id) => {
                    tracing::warn!(job = %id, error = %e, retry_in = ?backoff, "database out of reach");
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                }
                result => return result,
            }
        }
    }

    fn is_stopping(&self, id: &str) -> bool {
        self.running
            .lock()
            .map(|r| r.get(id).is_none_or(|j| j.reason().is_some()))
            .unwrap_or(true)
    }

    async fn store_event(
        &self,
        id: &str,
        lease: &Lease,
        files: &RunFiles,
        event: RunEvent,
    ) -> Result<(), EventError> {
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

/// A run event's kind, as logged: a checkpoint by its slot.
fn event_kind(event: &RunEvent) -> &'static str {
    match event {
        RunEvent::Episode(_) => "episode",
        RunEvent::Checkpoint(record) => record.kind.into(),
        RunEvent::Evaluation(_) => "evaluation",
    }
}

/// The state a finished run leaves its job in; `None` when the row is no longer ours.
fn settle(
    end: &Result<RunEnd, String>,
    reason: Option<&StopReason>,
) -> Option<(JobStatus, Option<String>)> {
    match (end, reason) {
        (_, Some(StopReason::LostLease)) => None,
        (_, Some(StopReason::Store(message))) => Some((JobStatus::Failed, Some(message.clone()))),
        (Err(message), _) => Some((JobStatus::Failed, Some(message.clone()))),
        (
            Ok(RunEnd {
                cancelled: false, ..
            }),
            _,
        ) => Some((JobStatus::Succeeded, None)),
        (Ok(_), Some(StopReason::Shutdown)) => Some((JobStatus::Queued, None)),
        (Ok(_), _) => Some((JobStatus::Cancelled, None)),
    }
}

/// The job thread's body: run the plan, forwarding events, and report how it ended. A panic
/// in the run is caught so it fails the job instead of the worker.
fn execute(
    runner: &dyn JobRunner,
    plan: Plan,
    cancel: &CancelToken,
    tx: mpsc::UnboundedSender<WorkerMsg>,
    pace: Pace,
) {
    let mut reporter = Reporter::new(tx.clone(), pace);
    let mut observer = |event: &RunEvent| reporter.report(event);
    let result = catch_unwind(AssertUnwindSafe(|| match &plan {
        Plan::Train(request) => runner
            .train(request, &mut observer, cancel)
            .map(|o| RunEnd {
                cancelled: o.cancelled,
                eval_summary: None,
            }),
        Plan::Eval(request, _) => runner
            .evaluate(request, &mut observer, cancel)
            .map(|o| RunEnd {
                cancelled: o.cancelled,
                eval_summary: o.summary,
            }),
    }));
    let end = match result {
        Ok(Ok(end)) => Ok(end),
        Ok(Err(e)) => Err(format!("{e:#}")),
        Err(panic) => Err(format!("the run panicked: {}", panic_message(&panic))),
    };
    // The run's end is reported once its last event is stored (or has failed).
    let end = match (end, reporter.wait_for_writer()) {
        (Ok(_), Err(e)) => Err(format!("{e:#}")),
        (end, _) => end,
    };
    tracing::debug!(
        events = reporter.reported,
        waited_ms = reporter.waited.as_millis() as u64,
        pace = ?reporter.pace,
        "the run's reports waited on the store"
    );
    let _ = tx.send(WorkerMsg::Done(end));
}

/// How far a run may go ahead of the writer storing its events.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Pace {
    /// A report waits for the previous event to be stored, not for its own.
    OneBehind,
    /// A report waits for its own event to be stored.
    Lockstep,
}

/// The job thread's side of the writer's channel.
struct Reporter {
    events: mpsc::UnboundedSender<WorkerMsg>,
    pace: Pace,
    /// Where the writer will say whether the last event handed over is stored.
    unacknowledged: Option<oneshot::Receiver<Result<(), String>>>,
    /// Events handed over, and the time this thread spent blocked on the writer: what the
    /// store costs the run beyond what the CLI pays.
    reported: u64,
    waited: Duration,
}

impl Reporter {
    fn new(events: mpsc::UnboundedSender<WorkerMsg>, pace: Pace) -> Reporter {
        Reporter {
            events,
            pace,
            unacknowledged: None,
            reported: 0,
            waited: Duration::ZERO,
        }
    }

    /// Hands one event to the writer, blocking this (job) thread as its pace says; an error
    /// is the failure to store this event or, one behind, the one before.
    fn report(&mut self, event: &RunEvent) -> anyhow::Result<()> {
        self.wait_for_writer()?;
        let (ack, stored) = oneshot::channel();
        self.events
            .send(WorkerMsg::Event(event.clone(), ack))
            .map_err(|_| anyhow::anyhow!("the service stopped listening to this run"))?;
        self.unacknowledged = Some(stored);
        self.reported += 1;
        if self.pace == Pace::Lockstep {
            self.wait_for_writer()?;
        }
        Ok(())
    }

    /// Blocks until every event handed over is stored.
    fn wait_for_writer(&mut self) -> anyhow::Result<()> {
        let Some(stored) = self.unacknowledged.take() else {
            return Ok(());
        };
        let started = std::time::Instant::now();
        let stored = stored.blocking_recv();
        self.waited += started.elapsed();
        match stored {
            Ok(Ok(())) => Ok(()),
            Ok(Err(message)) => Err(anyhow::anyhow!("storing a run event failed: {message}")),
            Err(_) => Err(anyhow::anyhow!(
                "the service stopped before storing an event"
            )),
        }
    }
}

fn panic_message(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ended(cancelled: bool) -> Result<RunEnd, String> {
        Ok(RunEnd {
            cancelled,
            eval_summary: None,
        })
    }

    #[test]
    fn settled_states() {
        assert_eq!(
            settle(&ended(false), None),
            Some((JobStatus::Succeeded, None))
        );
        assert_eq!(
            settle(&ended(true), Some(&StopReason::Shutdown)),
            Some((JobStatus::Queued, None))
        );
        assert_eq!(
            settle(&ended(true), Some(&StopReason::User)),
            Some((JobStatus::Cancelled, None))
        );
        assert_eq!(settle(&ended(true), Some(&StopReason::LostLease)), None);
        let failed = settle(&Err("boom".into()), None);
        assert_eq!(failed, Some((JobStatus::Failed, Some("boom".into()))));
        // A user's cancel that arrives after the run finished leaves it succeeded.
        assert_eq!(
            settle(&ended(false), Some(&StopReason::User)),
            Some((JobStatus::Succeeded, None))
        );
    }

    fn evaluation_event() -> RunEvent {
        RunEvent::Evaluation(EvaluationRecord {
            episode: 1,
            rules: kerb_agent::run::EpisodeRules::Standard,
            summary: ReturnSummary::of(&[1.0]).unwrap(),
        })
    }

    /// Runs `reports` reports of one event on a thread with `pace`; returns the writer's end
    /// of the channel, a counter of returned reports, and the thread.
    fn reporting(
        pace: Pace,
        reports: usize,
    ) -> (
        mpsc::UnboundedReceiver<WorkerMsg>,
        Arc<std::sync::atomic::AtomicUsize>,
        std::thread::JoinHandle<anyhow::Result<()>>,
    ) {
        let (tx, rx) = mpsc::unbounded_channel();
        let returned = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let counter = Arc::clone(&returned);
        let thread = std::thread::spawn(move || {
            let mut reporter = Reporter::new(tx, pace);
            for _ in 0..reports {
                reporter.report(&evaluation_event())?;
                counter.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            }
            reporter.wait_for_writer()
        });
        (rx, returned, thread)
    }

    fn next_ack(
        rx: &mut mpsc::UnboundedReceiver<WorkerMsg>,
    ) -> oneshot::Sender<Result<(), String>> {
        match rx.blocking_recv() {
            Some(WorkerMsg::Event(got, ack)) => {
                assert_eq!(got, evaluation_event());
                ack
            }
            _ => panic!("an event arrives"),
        }
    }

    fn reports_returned(counter: &std::sync::atomic::AtomicUsize) -> usize {
        std::thread::sleep(Duration::from_millis(50));
        counter.load(std::sync::atomic::Ordering::SeqCst)
    }

    #[test]
    fn one_behind_a_report_waits_for_the_previous_event_only() {
        let (mut rx, returned, thread) = reporting(Pace::OneBehind, 2);
        let first = next_ack(&mut rx);
        assert_eq!(reports_returned(&returned), 1, "the first returns unstored");
        assert!(rx.try_recv().is_err(), "the second waits for the first");
        first.send(Ok(())).unwrap();
        let second = next_ack(&mut rx);
        assert_eq!(reports_returned(&returned), 2);
        assert!(!thread.is_finished(), "the run's end waits for the last");
        second.send(Err("disk full".into())).unwrap();
        let error = thread.join().unwrap().unwrap_err();
        assert!(error.to_string().contains("disk full"), "{error}");
    }

    #[test]
    fn one_behind_the_previous_failure_stops_the_next_report() {
        let (mut rx, returned, thread) = reporting(Pace::OneBehind, 2);
        next_ack(&mut rx).send(Err("lease lost".into())).unwrap();
        let error = thread.join().unwrap().unwrap_err();
        assert!(error.to_string().contains("lease lost"), "{error}");
        assert_eq!(returned.load(std::sync::atomic::Ordering::SeqCst), 1);
        assert!(
            rx.try_recv().is_err(),
            "the second event was never handed over"
        );
    }

    #[test]
    fn in_lockstep_a_report_returns_only_once_stored() {
        let (mut rx, returned, thread) = reporting(Pace::Lockstep, 1);
        let ack = next_ack(&mut rx);
        assert_eq!(reports_returned(&returned), 0);
        ack.send(Ok(())).unwrap();
        thread.join().unwrap().unwrap();
        assert_eq!(returned.load(std::sync::atomic::Ordering::SeqCst), 1);
    }

    #[test]
    fn report_fails_when_the_writer_is_gone() {
        let (tx, rx) = mpsc::unbounded_channel();
        drop(rx);
        let mut reporter = Reporter::new(tx, Pace::OneBehind);
        assert!(reporter.report(&evaluation_event()).is_err());
    }

    #[test]
    fn the_first_stop_reason_wins() {
        let job = RunningJob {
            lease: Lease {
                owner: "w".into(),
                epoch: 1,
            },
            cancel: CancelToken::new(),
            reason: Arc::new(Mutex::new(None)),
        };
        job.stop(StopReason::User);
        job.stop(StopReason::Shutdown);
        assert_eq!(job.reason(), Some(StopReason::User));
        assert!(job.cancel.is_cancelled());
    }
}
