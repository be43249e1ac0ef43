//! The claim and heartbeat loop driven one [`Scheduler::tick`] at a time, on a real SQLite file
//! and a real local artifact directory, with kerb's real training loop held at a gate
//! ([`GatedRunner`]): a test knows which jobs are running, ticks, and asserts exact counts,
//! with no sleeps. Waits are on events (a run reaching the gate, the count of running jobs)
//! and end in a failure, not a pass, when they time out.

use super::*;
use crate::jobs::NewJob;
use crate::testing::{Gate, GatedRunner, Hold, Scratch};
use serde_json::json;

/// How long a test waits for the scheduler before calling it stuck.
const STUCK: Duration = Duration::from_secs(120);

/// A scheduler on a fresh SQLite file, its artifacts in a fresh directory.
struct Harness {
    _db: Scratch,
    _dir: tempfile::TempDir,
    url: String,
    store: Store,
    scheduler: Arc<Scheduler>,
    gate: Gate,
}

async fn harness(workers: usize, hold: Hold) -> Harness {
    let (db, url) = Scratch::sqlite();
    let store = Store::connect(&url).await.unwrap();
    let dir = tempfile::tempdir().unwrap();
    let artifacts = Artifacts::open(dir.path().join("artifacts").to_str().unwrap()).unwrap();
    let (runner, gate) = GatedRunner::new(hold);
    let config = SchedulerConfig {
        workers,
        job_threads: 1,
        lease: Duration::from_secs(60),
        tick: Duration::from_secs(3600),
        data_dir: dir.path().join("data"),
        artifacts,
    };
    let scheduler = Scheduler::new(store.clone(), runner, config);
    Harness {
        _db: db,
        _dir: dir,
        url,
        store,
        scheduler,
        gate,
    }
}

/// A short real training job: episodes of 30 frames, learning from the 8th decision.
fn short_train(episodes: u64, seed: u64) -> NewJob {
    NewJob::parse(&json!({
        "kind": "train", "preset": "seed", "seed": seed, "episodes": episodes,
        "hyperparameters": {
            "max_episode_steps": 30, "batch_size": 4, "buffer_size": 512, "learning_starts": 8
        }
    }))
    .unwrap()
}

impl Harness {
    async fn submit(&self, episodes: u64, seed: u64) -> String {
        let id = uuid::Uuid::new_v4().to_string();
        self.store
            .insert_job(&id, &short_train(episodes, seed))
            .await
            .unwrap();
        id
    }

    async fn tick(&self) -> Vec<String> {
        self.scheduler.tick().await.unwrap()
    }

    async fn row(&self, id: &str) -> JobRow {
        self.store.job(id).await.unwrap().unwrap()
    }

    async fn statuses(&self, ids: &[&String]) -> Vec<JobStatus> {
        let mut statuses = Vec::new();
        for id in ids {
            statuses.push(self.row(id).await.status);
        }
        statuses
    }

    /// Waits until fewer than `n` jobs run here.
    async fn running_below(&self, n: usize) {
        let mut count = self.scheduler.running.watch();
        let fewer = count.wait_for(|running| *running < n);
        let waited = tokio::time::timeout(STUCK, fewer).await;
        assert!(
            waited.is_ok(),
            "still {n} or more jobs running after {STUCK:?}"
        );
    }

    /// Writes to a job's row as another process would.
    async fn write_row(&self, statement: &'static str, id: &str) {
        let pool = sqlx::AnyPool::connect(&self.url).await.unwrap();
        let done = sqlx::query(statement)
            .bind(id)
            .execute(&pool)
            .await
            .unwrap();
        assert_eq!(done.rows_affected(), 1, "{statement}");
        pool.close().await;
    }

    fn reason(&self, id: &str) -> Option<StopReason> {
        self.scheduler.running.reason(id)
    }
}

#[tokio::test]
async fn tick_claims_up_to_the_worker_limit_while_runs_are_held() {
    let mut h = harness(2, Hold::AtStart).await;
    let (a, b, c) = (
        h.submit(2, 1).await,
        h.submit(2, 2).await,
        h.submit(2, 3).await,
    );

    assert_eq!(
        h.tick().await,
        [a.clone(), b.clone()],
        "two slots, oldest first"
    );
    let mut held = [h.gate.reached().await, h.gate.reached().await];
    held.sort();
    let mut expected = [a.clone(), b.clone()];
    expected.sort();
    assert_eq!(held, expected, "both runs are at the gate");
    let mut running = h.scheduler.running_jobs();
    running.sort();
    assert_eq!(running, expected);
    use JobStatus::{Queued, Running, Succeeded};
    assert_eq!(h.statuses(&[&a, &b, &c]).await, [Running, Running, Queued]);

    // Full: a tick renews the leases and claims nothing.
    assert!(h.tick().await.is_empty());
    assert_eq!(h.row(&c).await.attempts, 0);
    assert_eq!((h.row(&a).await.attempts, h.row(&b).await.attempts), (1, 1));

    // One run goes on and ends; its slot is free for the third job.
    h.gate.open();
    h.running_below(2).await;
    assert_eq!(h.tick().await, std::slice::from_ref(&c));
    assert_eq!(h.gate.reached().await, c);
    h.gate.open();
    h.gate.open();
    tokio::time::timeout(STUCK, h.scheduler.wait_idle())
        .await
        .unwrap();
    assert_eq!(
        h.statuses(&[&a, &b, &c]).await,
        [Succeeded, Succeeded, Succeeded]
    );
    for id in [&a, &b, &c] {
        let row = h.row(id).await;
        assert_eq!((row.episodes_done, row.attempts), (2, 1), "{row:?}");
    }
}

#[tokio::test]
async fn a_cancel_request_reaches_the_held_run_at_the_next_tick() {
    let mut h = harness(1, Hold::AtStart).await;
    let id = h.submit(1_000, 1).await;
    assert_eq!(h.tick().await, std::slice::from_ref(&id));
    assert_eq!(h.gate.reached().await, id);

    // Another process asks for the cancel: only the database knows until the next tick.
    let flagged = h.store.request_cancel(&id).await.unwrap().unwrap();
    assert_eq!(
        (flagged.status, flagged.cancel_requested),
        (JobStatus::Running, 1)
    );
    assert_eq!(h.reason(&id), None);
    assert!(h.tick().await.is_empty());
    assert_eq!(h.reason(&id), Some(StopReason::User));

    h.gate.open();
    tokio::time::timeout(STUCK, h.scheduler.wait_idle())
        .await
        .unwrap();
    let row = h.row(&id).await;
    assert_eq!(row.status, JobStatus::Cancelled, "{row:?}");
    assert!(row.episodes_done < 1_000, "{row:?}");
}

#[tokio::test]
async fn a_stolen_lease_is_found_at_the_next_tick_and_the_row_left_to_its_holder() {
    let mut h = harness(1, Hold::AtStart).await;
    let id = h.submit(1_000, 1).await;
    assert_eq!(h.tick().await, std::slice::from_ref(&id));
    assert_eq!(h.gate.reached().await, id);

    h.write_row(
        "UPDATE jobs SET lease_owner = 'another-worker', lease_epoch = lease_epoch + 1 \
         WHERE id = $1",
        &id,
    )
    .await;
    assert_eq!(h.reason(&id), None);
    assert!(h.tick().await.is_empty(), "the job is the other worker's");
    assert_eq!(h.reason(&id), Some(StopReason::LostLease));

    h.gate.open();
    tokio::time::timeout(STUCK, h.scheduler.wait_idle())
        .await
        .unwrap();
    let row = h.row(&id).await;
    assert_eq!(
        (row.status, row.lease_owner.as_deref(), row.episodes_done),
        (JobStatus::Running, Some("another-worker"), 0)
    );
}

#[tokio::test]
async fn an_expired_lease_is_requeued_and_rerun_only_once_its_old_run_has_stopped() {
    // Two slots, so that the tick does claim the job again while its old run holds one.
    let mut h = harness(2, Hold::AtStart).await;
    let id = h.submit(2, 1).await;
    assert_eq!(h.tick().await, std::slice::from_ref(&id));
    assert_eq!(h.gate.reached().await, id);

    // The lease ran out (the worker froze past it, say): the tick finds it lost, puts the job
    // back in the queue and claims it again, but its earlier run here is still stopping, so
    // the new claim goes straight back to the queue.
    h.write_row(
        "UPDATE jobs SET lease_expires_at = '2000-01-01T00:00:00.000Z' WHERE id = $1",
        &id,
    )
    .await;
    assert!(h.tick().await.is_empty());
    assert_eq!(h.reason(&id), Some(StopReason::LostLease));
    let row = h.row(&id).await;
    assert_eq!(
        (row.status, row.attempts, row.lease_owner),
        (JobStatus::Queued, 2, None)
    );

    h.gate.open();
    tokio::time::timeout(STUCK, h.scheduler.wait_idle())
        .await
        .unwrap();
    assert_eq!(
        h.tick().await,
        std::slice::from_ref(&id),
        "claimed once the old run ended"
    );
    assert_eq!(h.gate.reached().await, id);
    h.gate.open();
    tokio::time::timeout(STUCK, h.scheduler.wait_idle())
        .await
        .unwrap();
    let row = h.row(&id).await;
    assert_eq!(
        (row.status, row.attempts, row.episodes_done),
        (JobStatus::Succeeded, 3, 2)
    );
    let outcomes: Vec<Option<String>> = (h.store.claims(&id).await.unwrap())
        .into_iter()
        .map(|claim| claim.outcome)
        .collect();
    let outcome = |s: &str| Some(s.to_string());
    assert_eq!(
        outcomes,
        [outcome("expired"), outcome("queued"), outcome("succeeded")]
    );
}

#[tokio::test]
async fn a_poisoned_table_of_running_jobs_shuts_the_process_down() {
    let h = harness(1, Hold::AtStart).await;
    h.submit(1, 1).await;
    h.scheduler.running.poison();
    let shutdown = CancellationToken::new();
    // The loop's first tick is at once.
    let run = tokio::spawn(Arc::clone(&h.scheduler).run(shutdown.clone()));
    let ended = tokio::time::timeout(STUCK, run).await.unwrap();
    let panic = ended.expect_err("the scheduler task fails").into_panic();
    let message = panic.downcast_ref::<String>().cloned().unwrap_or_default();
    assert!(message.contains("running jobs is poisoned"), "{message}");
    assert!(
        shutdown.is_cancelled(),
        "the whole process is asked to stop"
    );
    let rows = h
        .store
        .list_jobs(None, None, 10, None)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(rows[0].status, JobStatus::Queued, "nothing was claimed");
}
