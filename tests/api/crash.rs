//! Crash safety of the episode record: the run goes on at most one event ahead of the store
//! (each event is committed before the next one is reported, so an episode before the
//! checkpoint row that skips it on resume), and an episode replayed after a crash between its
//! commit and its checkpoint replaces its row instead of duplicating it.

use crate::helpers::{Options, TestApp, short_train, spawn_app_with};
use kerb_agent::ddqn::DdqnAgent;
use kerb_agent::run::{
    self, CancelToken, EpisodeRecord, EvalOutcome, EvalRequest, RunEvent, TrainOutcome,
    TrainRequest,
};
use kerb_service::JobRunner;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(60);

/// The real training runner, with an observer that looks into the database right after each
/// event returns (for the row of the event before it), and that can stall in the window
/// between an episode's event and its checkpoint, where a kill -9 hurts most.
struct ProbingRunner {
    /// Stall (until cancelled) after reporting this episode, then end the run before its
    /// checkpoint is written.
    stall_after: Option<u64>,
    /// Each reported episode.
    seen: Mutex<Vec<EpisodeRecord>>,
    /// The event reported last.
    previous: Mutex<Option<RunEvent>>,
    /// Checkpoints reported.
    checkpoints: AtomicU64,
    /// Events whose row was looked for when the next event's `on_event` returned.
    checked: AtomicU64,
    /// Of those, the ones whose row was missing.
    missing: AtomicU64,
}

impl ProbingRunner {
    fn new(stall_after: Option<u64>) -> Arc<Self> {
        Arc::new(ProbingRunner {
            stall_after,
            seen: Mutex::new(Vec::new()),
            previous: Mutex::new(None),
            checkpoints: AtomicU64::new(0),
            checked: AtomicU64::new(0),
            missing: AtomicU64::new(0),
        })
    }

    fn episodes_seen(&self) -> Vec<u64> {
        self.seen
            .lock()
            .unwrap()
            .iter()
            .map(|s| s.episode)
            .collect()
    }

    fn wall_times_seen(&self) -> Vec<f64> {
        self.seen
            .lock()
            .unwrap()
            .iter()
            .map(|s| s.wall_time_s)
            .collect()
    }

    /// Probes the database after the real observer has taken `event`, for the row of the
    /// event before it. Returns the episode to stop in when this is the one to stall after
    /// (once the run is cancelled).
    fn probe(
        &self,
        probe: &Probe,
        event: &RunEvent,
        cancel: &CancelToken,
    ) -> anyhow::Result<Option<EpisodeRecord>> {
        let previous = self.previous.lock().unwrap().replace(event.clone());
        if let Some(previous) = previous {
            self.checked.fetch_add(1, Ordering::SeqCst);
            if !probe.stored(&previous)? {
                self.missing.fetch_add(1, Ordering::SeqCst);
            }
        }
        match event {
            RunEvent::Episode(record) => {
                self.seen.lock().unwrap().push(record.clone());
                if self.stall_after == Some(record.episode) {
                    while !cancel.is_cancelled() {
                        std::thread::sleep(Duration::from_millis(5));
                    }
                    return Ok(Some(record.clone()));
                }
            }
            RunEvent::Checkpoint(_) => {
                self.checkpoints.fetch_add(1, Ordering::SeqCst);
            }
            RunEvent::Evaluation(_) => {}
        }
        Ok(None)
    }
}

/// Counts rows from the job thread, through a connection of its own (as another process
/// reading the database after a crash would).
struct Probe {
    runtime: tokio::runtime::Runtime,
    pool: sqlx::SqlitePool,
    job_id: String,
}

impl Probe {
    /// The job's id and database, from its directory `<data>/jobs/<id>`.
    fn open(out_dir: &Path) -> anyhow::Result<Probe> {
        let job_id = out_dir
            .file_name()
            .and_then(|n| n.to_str())
            .ok_or_else(|| anyhow::anyhow!("no job id in {}", out_dir.display()))?
            .to_string();
        let db: PathBuf = out_dir
            .ancestors()
            .nth(2)
            .ok_or_else(|| anyhow::anyhow!("no data dir above {}", out_dir.display()))?
            .join("kerb.db");
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let pool = runtime.block_on(sqlx::SqlitePool::connect(&format!(
            "sqlite://{}",
            db.display()
        )))?;
        Ok(Probe {
            runtime,
            pool,
            job_id,
        })
    }

    /// Whether the row an event is stored as exists (evaluations are not probed).
    fn stored(&self, event: &RunEvent) -> anyhow::Result<bool> {
        let rows = match event {
            RunEvent::Episode(record) => self.episode_rows(record.episode)?,
            RunEvent::Checkpoint(c) => {
                let kind = serde_json::to_value(c.kind)?;
                self.checkpoint_rows(kind.as_str().unwrap_or(""), c.episode)?
            }
            RunEvent::Evaluation(_) => 1,
        };
        Ok(rows == 1)
    }

    /// Rows stored for episode `n` of the job.
    fn episode_rows(&self, n: u64) -> anyhow::Result<i64> {
        Ok(self.runtime.block_on(
            sqlx::query_scalar("SELECT COUNT(*) FROM episodes WHERE job_id = ? AND episode = ?")
                .bind(&self.job_id)
                .bind(n as i64)
                .fetch_one(&self.pool),
        )?)
    }

    /// Rows stored for the job's `kind` checkpoint written after `episode` episodes.
    fn checkpoint_rows(&self, kind: &str, episode: u64) -> anyhow::Result<i64> {
        Ok(self.runtime.block_on(
            sqlx::query_scalar(
                "SELECT COUNT(*) FROM checkpoints WHERE job_id = ? AND kind = ? AND episode = ?",
            )
            .bind(&self.job_id)
            .bind(kind)
            .bind(episode as i64)
            .fetch_one(&self.pool),
        )?)
    }
}

impl JobRunner for ProbingRunner {
    fn train(
        &self,
        request: &TrainRequest,
        observer: &mut dyn run::RunObserver,
        cancel: &CancelToken,
    ) -> anyhow::Result<TrainOutcome> {
        std::fs::create_dir_all(&request.out_dir)?;
        let probe = Probe::open(&request.out_dir)?;
        let mut stalled: Option<EpisodeRecord> = None;
        let mut probing = |event: &RunEvent| -> anyhow::Result<()> {
            observer.on_event(event)?;
            stalled = self.probe(&probe, event, cancel)?;
            // An error ends `run::train` at once, before the checkpoint that would follow.
            anyhow::ensure!(stalled.is_none(), "stopped inside the window");
            Ok(())
        };
        let result = run::train(request, &mut probing, cancel);
        match stalled {
            // Stopped inside the window: the episode is stored, its checkpoint is not, as a
            // kill -9 there would leave it. The job goes back to the queue like a shutdown.
            Some(record) => Ok(TrainOutcome {
                episodes_done: record.episode,
                global_step: record.global_step - record.steps,
                cancelled: true,
                stopped_early: false,
                policy: None,
            }),
            None => result,
        }
    }

    fn evaluate(
        &self,
        _request: &EvalRequest,
        _observer: &mut dyn run::RunObserver,
        _cancel: &CancelToken,
    ) -> anyhow::Result<EvalOutcome> {
        anyhow::bail!("this runner only trains")
    }
}

/// The wall times stored for a job's episodes, in episode order, read exactly from SQLite.
async fn stored_wall_times(app: &TestApp, id: &str) -> Vec<f64> {
    app.episode_column(
        id,
        "SELECT wall_time_s FROM episodes WHERE job_id = ? ORDER BY episode",
    )
    .await
}

/// Episodes done according to a checkpoint file's own metadata.
fn checkpoint_episode(path: &Path) -> String {
    let (_, metadata) = DdqnAgent::load(path).expect("a readable checkpoint");
    metadata[run::train::meta::EPISODE].clone()
}

#[tokio::test]
async fn each_event_is_committed_before_the_next_one_is_reported() {
    let runner = ProbingRunner::new(None);
    let app = spawn_app_with(Options {
        runner: runner.clone(),
        ..Options::default()
    })
    .await;
    let id = app.submit(&short_train(6, 0)).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let job = app.wait_for(&id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(runner.episodes_seen(), (0..6).collect::<Vec<_>>());
    assert_eq!(
        runner.checkpoints.load(Ordering::SeqCst),
        6,
        "a latest per episode"
    );
    assert_eq!(
        runner.checked.load(Ordering::SeqCst),
        11,
        "every event but the last"
    );
    assert_eq!(runner.missing.load(Ordering::SeqCst), 0);
    assert_eq!(app.stored_episodes(&id).await, (0..6).collect::<Vec<i64>>());
    app.stop().await;
}

#[tokio::test]
async fn an_episode_replayed_after_a_crash_replaces_its_row() {
    let first = ProbingRunner::new(Some(2));
    let app = spawn_app_with(Options {
        runner: first.clone(),
        ..Options::default()
    })
    .await;
    let id = app.submit(&short_train(5, 0)).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    app.wait_for_episodes(&id, 3, WAIT).await;
    // Episode 2 is committed but the checkpoint still says 2 episodes are done: the state a
    // kill -9 between the commit and the checkpoint leaves behind.
    let dir = app.stop().await;
    let latest: PathBuf = run::train::latest_checkpoint(&dir.path().join("jobs").join(&id));
    assert_eq!(checkpoint_episode(&latest), "2");
    assert_eq!(first.episodes_seen(), [0, 1, 2]);

    let second = ProbingRunner::new(None);
    let again = spawn_app_with(Options {
        runner: second.clone(),
        data_dir: Some(dir),
        ..Options::default()
    })
    .await;
    let job = again.wait_for(&id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(
        second.episodes_seen(),
        [2, 3, 4],
        "the resumed run plays episode 2 again"
    );
    assert_eq!(again.stored_episodes(&id).await, [0, 1, 2, 3, 4]);
    let (played_first, replayed) = (first.wall_times_seen(), second.wall_times_seen());
    assert_ne!(
        played_first[2], replayed[0],
        "two plays of episode 2 told apart"
    );
    let mut expected = played_first[..2].to_vec();
    expected.extend(&replayed);
    assert_eq!(
        stored_wall_times(&again, &id).await,
        expected,
        "the replay's values win"
    );
    assert_eq!(job["progress"]["episodes_done"], 5);
    assert_eq!(checkpoint_episode(&latest), "5");
    again.stop().await;
}
