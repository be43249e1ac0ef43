//! The scheduler: claims queued jobs with a lease, runs each on its own OS thread, keeps the
//! lease alive with heartbeats, and turns the run's events into stored rows and live events.
//!
//! Sync and async meet at one channel per job: the run's observer sends every [`RunEvent`]
//! into it, and an async writer task drains it, in order, into the store and the broadcast
//! channel. The observer runs one event ahead of the writer: a report
//! first waits until the previous event is stored, then hands over its own and returns, so
//! the writer uploads a boundary's checkpoint while the run plays the next episode. That is
//! safe because a run resumes from the store's latest checkpoint row, never from its local
//! files, and the writer stores in order: a checkpoint row exists only once every episode
//! before it is committed, a kill -9 at any moment loses no episode, and an episode replayed
//! after a crash overwrites its row. A local file is never rewritten while the writer may
//! still read it: the next write of the same file comes after a later report, which waited.
//! The lease (owner, expiry, heartbeat,
//! attempts, cancel flag) lives in the `jobs` row, so a job whose worker died is found by its
//! expired lease and resumed from its latest checkpoint.
//!
//! One job per file: this one is the claim and heartbeat loop ([`Scheduler::tick`]);
//! `job.rs` the job thread and what a run's end makes of its job; `reporter.rs` the job
//! thread's side of the event channel; `writer.rs` the async side, which stores the events
//! and settles the job; `running.rs` the table of local runs; `housekeeping.rs` the removal
//! of abandoned epochs' objects ([`remove_abandoned_epochs`]); `paths.rs` where a job's
//! files lie; `runner.rs` the seam to the RL core ([`JobRunner`]).
//!
//! [`RunEvent`]: kerb_agent::run::RunEvent

mod housekeeping;
mod job;
mod paths;
mod reporter;
mod runner;
mod running;
#[cfg(test)]
mod tests;
mod writer;

pub use housekeeping::remove_abandoned_epochs;
pub use paths::{eval_checkpoint_path, eval_member_path, job_dir, replay_path};
pub use runner::{CoreRunner, JobRunner};
pub use writer::PersistError;

use super::artifacts::Artifacts;
use super::events::JobEvent;
use super::jobs::{CheckpointSlot, CheckpointWhich, JobSettings, JobStatus};
use super::run_files::RunFiles;
use super::store::{JobRow, Lease, Store, StoreError};
use futures::FutureExt;
use job::{Plan, execute};
use kerb_agent::run::{CheckpointKind, EvalRequest, PolicyRule, TrainRequest};
use running::{RunningJob, RunningJobs, StopReason};
use serde_json::Value;
use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{broadcast, mpsc};
use tokio_util::sync::CancellationToken;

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

/// The job scheduler of one worker process.
pub struct Scheduler {
    store: Store,
    runner: Arc<dyn JobRunner>,
    config: SchedulerConfig,
    owner: String,
    events: broadcast::Sender<JobEvent>,
    running: RunningJobs,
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
            running: RunningJobs::new(),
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

    /// Jobs running in this process. Panics if a thread panicked while changing the table of
    /// running jobs (see `running.rs`).
    pub fn running_jobs(&self) -> Vec<String> {
        self.running.ids()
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
        self.running.stop(job_id, StopReason::User);
    }

    /// Runs until `shutdown`, then stops every local run (they go back to the queue, to resume
    /// from their last episode boundary) and waits for their threads to end. A tick that
    /// panics (the table of running jobs poisoned) shuts the whole process down, with the
    /// panic as the scheduler task's failure, rather than leaving a worker that serves its
    /// health endpoint and runs nothing; its jobs' leases expire and other workers resume them.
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
            match AssertUnwindSafe(self.tick()).catch_unwind().await {
                Ok(result) => self.log_errors("scheduler tick", result),
                Err(panic) => {
                    tracing::error!("the scheduler failed; shutting the process down");
                    shutdown.cancel();
                    std::panic::resume_unwind(panic);
                }
            }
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
        while self.running.len() < self.config.workers {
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
        let mut count = self.running.watch();
        let _ = count.wait_for(|n| *n == 0).await;
    }

    /// Stops every local run and waits for them, heartbeating meanwhile: a run may take a
    /// while to reach a step boundary, and its lease must outlast it so that it can hand the
    /// job back to the queue itself.
    async fn stop_all(&self) {
        self.running.stop_all(StopReason::Shutdown);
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
        for (id, lease) in self.running.leases() {
            if !self.store.heartbeat(&id, &lease, self.config.lease).await? {
                tracing::warn!(job = %id, "lease lost; stopping the local run");
                self.running.stop(&id, StopReason::LostLease);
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
        let data_dir = &self.config.data_dir;
        match JobSettings::from_json(row.kind, settings).map_err(|e| e.to_string())? {
            JobSettings::Train(hyperparameters) => Ok(Plan::Train(TrainRequest {
                hyperparameters: *hyperparameters,
                seed: row.seed as u64,
                out_dir: job_dir(data_dir, &row.id),
                // Always resume: a job that never checkpointed simply starts fresh.
                resume: true,
                threads: self.config.job_threads,
            })),
            JobSettings::Eval(settings) => Ok(Plan::Eval(
                EvalRequest {
                    checkpoint: eval_checkpoint_path(data_dir, &row.id),
                    ensemble: (0..settings.ensemble.len())
                        .map(|index| eval_member_path(data_dir, &row.id, index))
                        .collect(),
                    episodes: settings.episodes,
                    seed: settings.seed,
                    rules: settings.rules,
                    action_repeat: settings.action_repeat,
                    max_episode_steps: settings.max_episode_steps,
                    domain_randomize: settings.domain_randomize,
                    record_gif: settings.record.then(|| replay_path(data_dir, &row.id)),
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
        if self.running.contains(&id) {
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
        if let Err(message) = self.restore_files(&id, &plan, &files).await {
            self.fail_unstarted(&id, &lease, &message).await;
            return true;
        }
        let eval_settings = match &plan {
            Plan::Eval(_, settings) => Some(settings.clone()),
            Plan::Train(_) => None,
        };
        let job = RunningJob::new(lease.clone());
        let cancel = job.cancel.clone();
        if row.cancel_requested != 0 {
            job.stop(StopReason::User);
        }
        self.running.insert(&id, job);
        self.publish_status(&id, JobStatus::Running);
        let (tx, rx) = mpsc::unbounded_channel();
        let runner = Arc::clone(&self.runner);
        let spawned = std::thread::Builder::new()
            .name(format!("job-{}", &id[..id.len().min(8)]))
            .spawn(move || execute(runner.as_ref(), plan, &cancel, tx));
        if let Err(e) = spawned {
            self.forget(&id);
            let message = format!("could not start a job thread: {e}");
            self.fail_unstarted(&id, &lease, &message).await;
            return true;
        }
        tokio::spawn(Arc::clone(self).write_events(id, lease, files, rx, eval_settings));
        true
    }

    /// Fetches what a run starts from into its working directory.
    async fn restore_files(&self, id: &str, plan: &Plan, files: &RunFiles) -> Result<(), String> {
        let restored = match plan {
            Plan::Train(request) => {
                let latest = CheckpointWhich::Slot(CheckpointSlot::Latest);
                let row = self
                    .store
                    .find_checkpoint(id, &latest)
                    .await
                    .map_err(|e| e.to_string())?;
                // A run that distils at its end reads its validated checkpoints again.
                let mut teachers = Vec::new();
                if let PolicyRule::Distil(_) = request.hyperparameters.run.policy {
                    teachers = self
                        .store
                        .checkpoints(id)
                        .await
                        .map_err(|e| e.to_string())?;
                    teachers.retain(|c| c.kind == CheckpointKind::Periodic);
                }
                files.restore_training(row.as_ref(), &teachers).await
            }
            Plan::Eval(request, _) => files.restore_evaluation(request).await,
        };
        restored.map_err(|e| format!("could not fetch the job's files: {e}"))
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
        let job = self.running.remove(id);
        self.wake();
        job
    }
}
