//! Crash safety of the episode record: every reported episode is committed before the run
//! moves on (so before the checkpoint that skips it on resume), and an episode replayed after
//! a crash between its commit and its checkpoint replaces its row instead of duplicating it.

use crate::helpers::{Options, spawn_app_with};
use kerb::run::{
    CancelToken, CheckpointKind, CheckpointRecord, EpisodeRecord, EvalOutcome, EvalRequest,
    RunEvent, RunObserver, TrainOutcome, TrainRequest,
};
use kerb::service::JobRunner;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(15);

/// A runner with the real runner's order of work (episode event, then the `latest`
/// checkpoint) that looks into the database right after each event returns, and can stall
/// in the window between an episode's event and its checkpoint, where a kill -9 hurts most.
struct ProbingRunner {
    /// Stall (until cancelled) after reporting this episode, before its checkpoint.
    stall_after: Option<u64>,
    /// Added to every return, so a replayed episode is told apart from its first play.
    return_offset: f64,
    /// (episode, whether its row was in the database when `on_event` returned).
    seen: Mutex<Vec<(u64, bool)>>,
    /// Checkpoints whose row was missing when `on_event` returned.
    missing_checkpoints: AtomicU64,
}

impl ProbingRunner {
    fn new(stall_after: Option<u64>, return_offset: f64) -> Arc<Self> {
        Arc::new(ProbingRunner {
            stall_after,
            return_offset,
            seen: Mutex::new(Vec::new()),
            missing_checkpoints: AtomicU64::new(0),
        })
    }

    fn record(&self, n: u64) -> EpisodeRecord {
        EpisodeRecord {
            episode: n,
            seed: n,
            steps: 40,
            decisions: 10,
            episodic_return: self.return_offset + n as f64,
            clipped_return: None,
            tiles_visited: 3,
            total_tiles: 280,
            exploration_rate: 0.5,
            td_loss: None,
            q_values: None,
            global_step: 40 * (n + 1),
            wall_time_s: 0.01,
            end_reason: "truncated".into(),
        }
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

    fn count(&self, query: &str, episode: u64) -> anyhow::Result<i64> {
        let sql = sqlx::AssertSqlSafe(query.to_string());
        Ok(self.runtime.block_on(
            sqlx::query_scalar(sql)
                .bind(&self.job_id)
                .bind(episode as i64)
                .fetch_one(&self.pool),
        )?)
    }
}

impl JobRunner for ProbingRunner {
    fn train(
        &self,
        request: &TrainRequest,
        observer: &mut dyn RunObserver,
        cancel: &CancelToken,
    ) -> anyhow::Result<TrainOutcome> {
        std::fs::create_dir_all(&request.out_dir)?;
        let probe = Probe::open(&request.out_dir)?;
        let latest = request.out_dir.join("latest.safetensors");
        let mut next: u64 = match std::fs::read_to_string(&latest) {
            Ok(text) => text.parse()?,
            Err(_) => 0,
        };
        let total = request.hyperparameters.run.episodes;
        while next < total {
            observer.on_event(&RunEvent::Episode(self.record(next)))?;
            let stored = probe.count(
                "SELECT COUNT(*) FROM episodes WHERE job_id = ? AND episode = ?",
                next,
            )? == 1;
            self.seen.lock().unwrap().push((next, stored));
            if self.stall_after == Some(next) {
                while !cancel.is_cancelled() {
                    std::thread::sleep(Duration::from_millis(5));
                }
                // Stopped inside the window: the episode is stored, its checkpoint is not.
                return Ok(TrainOutcome {
                    episodes_done: next,
                    global_step: 40 * next,
                    cancelled: true,
                });
            }
            next += 1;
            std::fs::write(&latest, next.to_string())?;
            observer.on_event(&RunEvent::Checkpoint(CheckpointRecord {
                kind: CheckpointKind::Latest,
                episode: next,
                global_step: 40 * next,
                path: latest.clone(),
                eval_mean_return: None,
            }))?;
            let recorded = probe.count(
                "SELECT COUNT(*) FROM checkpoints WHERE job_id = ? AND episode = ?",
                next,
            )?;
            if recorded != 1 {
                self.missing_checkpoints.fetch_add(1, Ordering::SeqCst);
            }
        }
        Ok(TrainOutcome {
            episodes_done: next,
            global_step: 40 * next,
            cancelled: false,
        })
    }

    fn evaluate(
        &self,
        _request: &EvalRequest,
        _observer: &mut dyn RunObserver,
        _cancel: &CancelToken,
    ) -> anyhow::Result<EvalOutcome> {
        anyhow::bail!("this runner only trains")
    }
}

#[tokio::test]
async fn events_are_committed_before_on_event_returns() {
    let runner = ProbingRunner::new(None, 0.0);
    let app = spawn_app_with(Options {
        runner: runner.clone(),
        ..Options::default()
    })
    .await;
    let id = app.submit(&json!({"kind": "train", "episodes": 6})).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let job = app.wait_for(&id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let seen = runner.seen.lock().unwrap().clone();
    assert_eq!(seen, (0..6).map(|n| (n, true)).collect::<Vec<_>>());
    assert_eq!(runner.missing_checkpoints.load(Ordering::SeqCst), 0);
    app.stop().await;
}

#[tokio::test]
async fn an_episode_replayed_after_a_crash_replaces_its_row() {
    let first = ProbingRunner::new(Some(2), 0.0);
    let app = spawn_app_with(Options {
        runner: first.clone(),
        ..Options::default()
    })
    .await;
    let id = app.submit(&json!({"kind": "train", "episodes": 5})).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    app.wait_for_episodes(&id, 3, WAIT).await;
    // Episode 2 is committed but the checkpoint still says 2 episodes are done: the state a
    // kill -9 between the commit and the checkpoint leaves behind.
    let dir = app.stop().await;
    assert_eq!(
        std::fs::read_to_string(dir.path().join("jobs").join(&id).join("latest.safetensors"))
            .unwrap(),
        "2"
    );

    let second = ProbingRunner::new(None, 100.0);
    let again = spawn_app_with(Options {
        runner: second.clone(),
        data_dir: Some(dir),
        ..Options::default()
    })
    .await;
    let job = again.wait_for(&id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let replayed: Vec<u64> = second.seen.lock().unwrap().iter().map(|s| s.0).collect();
    assert_eq!(replayed, [2, 3, 4], "the resumed run plays episode 2 again");
    assert_eq!(again.stored_episodes(&id).await, [0, 1, 2, 3, 4]);
    let episodes: serde_json::Value = again
        .get(&format!("/v1/jobs/{id}/episodes"))
        .await
        .json()
        .await
        .unwrap();
    let returns: Vec<f64> = episodes["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["episodic_return"].as_f64().unwrap())
        .collect();
    assert_eq!(
        returns,
        [0.0, 1.0, 102.0, 103.0, 104.0],
        "the replay's values win"
    );
    assert_eq!(job["progress"]["episodes_done"], 5);
    again.stop().await;
}
