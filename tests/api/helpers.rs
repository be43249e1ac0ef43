//! `spawn_app()` and friends: a fresh data directory, database and port per test.

use kerb::run::{
    CancelToken, CheckpointKind, CheckpointRecord, EpisodeRecord, EvalOutcome, EvalRequest,
    ReturnSummary, RunEvent, RunObserver, TrainOutcome, TrainRequest,
};
use kerb::service::config::ServiceConfig;
use kerb::service::{Application, JobRunner};
use serde_json::{Value, json};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, Once};
use std::time::{Duration, Instant};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

/// The tiny training job the suite uses with the real runner.
pub fn tiny_train() -> Value {
    json!({
        "kind": "train",
        "preset": "seed",
        "seed": 1,
        "hyperparameters": {
            "episodes": 3, "max_episode_steps": 60, "batch_size": 4, "buffer_size": 200,
            "learning_starts": 8, "checkpoint_interval": 1, "eval_interval": 2, "eval_episodes": 1
        }
    })
}

fn init_logging() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("TEST_LOG").is_some() {
            tracing_subscriber::fmt()
                .with_env_filter("info,kerb=debug")
                .with_test_writer()
                .init();
        }
    });
}

/// How a test app differs from the defaults.
pub struct Options {
    /// The job runner (the real RL core unless a test needs scripted timing).
    pub runner: Arc<dyn JobRunner>,
    /// Concurrency limit.
    pub max_jobs: usize,
    /// Bearer token.
    pub token: Option<String>,
    /// Reuse this data directory (restart tests).
    pub data_dir: Option<Arc<tempfile::TempDir>>,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            runner: Arc::new(kerb::service::CoreRunner),
            max_jobs: 1,
            token: None,
            data_dir: None,
        }
    }
}

/// A running server.
pub struct TestApp {
    pub address: String,
    pub client: reqwest::Client,
    pub dir: Arc<tempfile::TempDir>,
    pub token: Option<String>,
    shutdown: CancellationToken,
    handle: JoinHandle<anyhow::Result<()>>,
}

/// A server with the real runner on a fresh data directory.
pub async fn spawn_app() -> TestApp {
    spawn_app_with(Options::default()).await
}

/// A server with `options`.
pub async fn spawn_app_with(options: Options) -> TestApp {
    init_logging();
    let dir = options
        .data_dir
        .unwrap_or_else(|| Arc::new(tempfile::tempdir().expect("temp dir")));
    let mut config = ServiceConfig::for_data_dir(dir.path());
    config.max_jobs = options.max_jobs;
    config.token = options.token.clone();
    config.lease_secs = 2;
    config.tick_ms = 50;
    let app = Application::build_with_runner(config, options.runner)
        .await
        .expect("the app builds");
    let address = format!("http://{}", app.address());
    let shutdown = app.shutdown_token();
    let handle = tokio::spawn(app.run_until_stopped());
    TestApp {
        address,
        client: reqwest::Client::new(),
        dir,
        token: options.token,
        shutdown,
        handle,
    }
}

impl TestApp {
    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.address, path)
    }

    fn authed(&self, request: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        match &self.token {
            Some(t) => request.bearer_auth(t),
            None => request,
        }
    }

    pub async fn get(&self, path: &str) -> reqwest::Response {
        self.authed(self.client.get(self.url(path)))
            .send()
            .await
            .expect("request")
    }

    pub async fn post(&self, path: &str) -> reqwest::Response {
        self.authed(self.client.post(self.url(path)))
            .send()
            .await
            .expect("request")
    }

    pub async fn delete(&self, path: &str) -> reqwest::Response {
        self.authed(self.client.delete(self.url(path)))
            .send()
            .await
            .expect("request")
    }

    pub async fn post_job(&self, body: &Value) -> reqwest::Response {
        self.authed(self.client.post(self.url("/v1/jobs")).json(body))
            .send()
            .await
            .expect("request")
    }

    /// Submits and returns the created job's JSON.
    pub async fn submit(&self, body: &Value) -> Value {
        let response = self.post_job(body).await;
        assert_eq!(response.status(), 201, "submission refused");
        response.json().await.expect("job json")
    }

    pub async fn job(&self, id: &str) -> Value {
        self.get(&format!("/v1/jobs/{id}"))
            .await
            .json()
            .await
            .expect("job json")
    }

    /// Polls until the job is in one of `statuses`.
    pub async fn wait_for(&self, id: &str, statuses: &[&str], timeout: Duration) -> Value {
        let deadline = Instant::now() + timeout;
        loop {
            let job = self.job(id).await;
            if statuses.contains(&job["status"].as_str().unwrap_or("")) {
                return job;
            }
            assert!(
                Instant::now() < deadline,
                "job {id} never reached {statuses:?}: {job}"
            );
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
    }

    /// Polls until the job has stored at least `n` episodes.
    pub async fn wait_for_episodes(&self, id: &str, n: i64, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        loop {
            let job = self.job(id).await;
            if job["progress"]["episodes_done"].as_i64().unwrap_or(0) >= n {
                return;
            }
            assert_ne!(job["status"], "failed", "{job}");
            assert!(
                Instant::now() < deadline,
                "job {id} never reached {n} episodes"
            );
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
    }

    /// Row counts of (jobs, episodes, checkpoints, evaluations), read from the database.
    pub async fn rows(&self) -> [i64; 4] {
        let url = format!("sqlite://{}", self.dir.path().join("kerb.db").display());
        let pool = sqlx::SqlitePool::connect(&url).await.expect("db");
        let mut out = [0; 4];
        let queries = [
            "SELECT COUNT(*) FROM jobs",
            "SELECT COUNT(*) FROM episodes",
            "SELECT COUNT(*) FROM checkpoints",
            "SELECT COUNT(*) FROM evaluations",
        ];
        for (slot, q) in out.iter_mut().zip(queries) {
            *slot = sqlx::query_scalar(q).fetch_one(&pool).await.expect("count");
        }
        pool.close().await;
        out
    }

    /// Episode numbers stored for a job, straight from the database.
    pub async fn stored_episodes(&self, id: &str) -> Vec<i64> {
        let url = format!("sqlite://{}", self.dir.path().join("kerb.db").display());
        let pool = sqlx::SqlitePool::connect(&url).await.expect("db");
        let rows =
            sqlx::query_scalar("SELECT episode FROM episodes WHERE job_id = ? ORDER BY episode")
                .bind(id)
                .fetch_all(&pool)
                .await
                .expect("episodes");
        pool.close().await;
        rows
    }

    /// Graceful shutdown, as on SIGTERM; returns the data directory for a restart.
    pub async fn stop(self) -> Arc<tempfile::TempDir> {
        self.shutdown.cancel();
        tokio::time::timeout(Duration::from_secs(20), self.handle)
            .await
            .expect("the server stops in time")
            .expect("server task")
            .expect("clean shutdown");
        self.dir
    }
}

/// Asserts an error response's status and code; returns its body.
pub async fn assert_error(response: reqwest::Response, status: u16, code: &str) -> Value {
    assert_eq!(response.status(), status, "status");
    let body: Value = response.json().await.expect("error body is JSON");
    assert_eq!(body["error"]["code"], code, "{body}");
    assert!(body["error"]["message"].is_string(), "{body}");
    body
}

/// A stand-in for the RL core with exact timing, for the scheduler's own mechanics
/// (concurrency, ordering, cancel, restart). It behaves like the real runner's contract: one
/// event per episode, a `latest` checkpoint after each, resume from that checkpoint, and a
/// final checkpoint when cancelled.
pub struct ScriptedRunner {
    /// Time per episode.
    pub episode_time: Duration,
    running: AtomicUsize,
    /// Most runs seen at once.
    pub peak: AtomicUsize,
    /// Run seeds in the order runs started.
    pub started: Mutex<Vec<u64>>,
}

impl ScriptedRunner {
    pub fn new(episode_time: Duration) -> Arc<Self> {
        Arc::new(ScriptedRunner {
            episode_time,
            running: AtomicUsize::new(0),
            peak: AtomicUsize::new(0),
            started: Mutex::new(Vec::new()),
        })
    }

    fn episode(n: u64) -> EpisodeRecord {
        EpisodeRecord {
            episode: n,
            seed: n,
            steps: 50,
            decisions: 13,
            episodic_return: n as f64 * 1.5 - 2.0,
            clipped_return: None,
            tiles_visited: n,
            total_tiles: 280,
            exploration_rate: 1.0 / (n + 1) as f64,
            td_loss: Some(0.25),
            q_values: None,
            global_step: 50 * (n + 1),
            wall_time_s: 0.01,
            end_reason: "truncated".into(),
        }
    }

    fn checkpoint(
        path: PathBuf,
        episode: u64,
        observer: &mut dyn RunObserver,
    ) -> anyhow::Result<()> {
        std::fs::write(&path, episode.to_string())?;
        observer.on_event(&RunEvent::Checkpoint(CheckpointRecord {
            kind: CheckpointKind::Latest,
            episode,
            global_step: 50 * episode,
            path,
            eval_mean_return: None,
        }))
    }
}

impl JobRunner for ScriptedRunner {
    fn train(
        &self,
        request: &TrainRequest,
        observer: &mut dyn RunObserver,
        cancel: &CancelToken,
    ) -> anyhow::Result<TrainOutcome> {
        let now = self.running.fetch_add(1, Ordering::SeqCst) + 1;
        self.peak.fetch_max(now, Ordering::SeqCst);
        self.started.lock().unwrap().push(request.seed);
        std::fs::create_dir_all(&request.out_dir)?;
        let latest = request.out_dir.join("latest.safetensors");
        let mut next: u64 = match std::fs::read_to_string(&latest) {
            Ok(text) if request.resume => text.parse()?,
            _ => 0,
        };
        let total = request.hyperparameters.run.episodes;
        let mut cancelled = false;
        while next < total {
            if cancel.is_cancelled() {
                cancelled = true;
                break;
            }
            std::thread::sleep(self.episode_time);
            observer.on_event(&RunEvent::Episode(Self::episode(next)))?;
            next += 1;
            Self::checkpoint(latest.clone(), next, observer)?;
        }
        self.running.fetch_sub(1, Ordering::SeqCst);
        Ok(TrainOutcome {
            episodes_done: next,
            global_step: 50 * next,
            cancelled,
        })
    }

    fn evaluate(
        &self,
        request: &EvalRequest,
        observer: &mut dyn RunObserver,
        _cancel: &CancelToken,
    ) -> anyhow::Result<EvalOutcome> {
        anyhow::ensure!(request.checkpoint.exists(), "checkpoint missing");
        let episodes: Vec<EpisodeRecord> = (0..request.episodes).map(Self::episode).collect();
        for episode in &episodes {
            observer.on_event(&RunEvent::Episode(episode.clone()))?;
        }
        let returns: Vec<f64> = episodes.iter().map(|e| e.episodic_return).collect();
        Ok(EvalOutcome {
            summary: ReturnSummary::of(&returns),
            cancelled: false,
            trained_episodes: None,
        })
    }
}
