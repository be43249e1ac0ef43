//! Fencing: a worker that lost its lease, and does not know it yet, writes nothing. The run
//! is held at an episode's report while the test gives the job to another owner in the
//! database (a new lease epoch, as a claim would); heartbeats are too far apart to notice,
//! so the only thing between the stale run and the job's rows is the store's fence.

use crate::helpers::{Options, short_train, spawn_app_with};
use kerb_agent::run::{
    self, CancelToken, EvalOutcome, EvalRequest, RunEvent, RunObserver, TrainOutcome, TrainRequest,
};
use kerb_service::JobRunner;
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

const HELD_EPISODE: u64 = 3;

/// The real runner, whose observer stops before reporting episode [`HELD_EPISODE`] until
/// the test lets it go on.
struct GateRunner {
    reached: Mutex<Sender<()>>,
    open: Mutex<Receiver<()>>,
    /// How the run ended: its error, if it failed.
    ended: Mutex<Sender<Option<String>>>,
}

impl JobRunner for GateRunner {
    fn train(
        &self,
        request: &TrainRequest,
        observer: &mut dyn RunObserver,
        cancel: &CancelToken,
    ) -> anyhow::Result<TrainOutcome> {
        let mut gated = |event: &RunEvent| {
            if matches!(event, RunEvent::Episode(e) if e.episode == HELD_EPISODE) {
                self.reached.lock().unwrap().send(()).unwrap();
                self.open.lock().unwrap().recv().unwrap();
            }
            observer.on_event(event)
        };
        let outcome = run::train(request, &mut gated, cancel);
        let error = outcome.as_ref().err().map(|e| format!("{e:#}"));
        self.ended.lock().unwrap().send(error).unwrap();
        outcome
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

#[tokio::test]
async fn a_run_that_lost_its_lease_unknowingly_writes_nothing() {
    let (reached_tx, reached) = channel();
    let (open, open_rx) = channel();
    let (ended_tx, ended) = channel();
    let runner = Arc::new(GateRunner {
        reached: Mutex::new(reached_tx),
        open: Mutex::new(open_rx),
        ended: Mutex::new(ended_tx),
    });
    let app = spawn_app_with(Options {
        runner,
        // No heartbeat during the test: the submission wakes the scheduler to claim.
        tick_ms: 600_000,
        ..Options::default()
    })
    .await;
    let id = app.submit(&short_train(20, 0)).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    tokio::task::spawn_blocking(move || reached.recv_timeout(Duration::from_secs(60)))
        .await
        .unwrap()
        .expect("the run reaches the held episode");

    let url = format!("sqlite://{}", app.dir.path().join("kerb.db").display());
    let pool = sqlx::SqlitePool::connect(&url).await.unwrap();
    let taken = sqlx::query(
        "UPDATE jobs SET lease_owner = 'another-worker', lease_epoch = lease_epoch + 1 \
         WHERE id = ?",
    )
    .bind(&id)
    .execute(&pool)
    .await
    .unwrap();
    assert_eq!(taken.rows_affected(), 1);
    open.send(()).unwrap();

    // The refused report ends the run, knowing why; the job is left to its new owner.
    let error = tokio::task::spawn_blocking(move || ended.recv_timeout(Duration::from_secs(60)))
        .await
        .unwrap()
        .expect("the run ends");
    let error = error.expect("the run fails at the refused report");
    assert!(error.contains("no longer held"), "{error}");
    let dir = app.stop().await;
    let _keep = dir;
    let (status, owner, failure): (String, String, Option<String>) =
        sqlx::query_as("SELECT status, lease_owner, error FROM jobs WHERE id = ?")
            .bind(&id)
            .fetch_one(&pool)
            .await
            .unwrap();
    assert_eq!(
        (status.as_str(), owner.as_str(), failure),
        ("running", "another-worker", None)
    );
    let episodes: Vec<i64> =
        sqlx::query_scalar("SELECT episode FROM episodes WHERE job_id = ? ORDER BY episode")
            .bind(&id)
            .fetch_all(&pool)
            .await
            .unwrap();
    assert_eq!(episodes, (0..HELD_EPISODE as i64).collect::<Vec<_>>());
}
