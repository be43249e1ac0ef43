//! `spawn_app()` and friends: a fresh data directory, database and port per test.

use kerb_service::config::ServiceConfig;
use kerb_service::{Application, JobRunner};
use serde_json::{Value, json};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Once};
use std::time::{Duration, Instant};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

/// The tiny training job the suite uses with the real runner.
pub(crate) fn tiny_train() -> Value {
    json!({
        "kind": "train",
        "preset": "seed",
        "seed": 1,
        "hyperparameters": {
            "episodes": 3, "max_episode_steps": 60, "batch_size": 4, "buffer_size": 512,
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

/// A short real training job for the scheduler's tests: the seed preset on 30-frame
/// episodes (10 decisions), learning from the 8th decision on batches of 4, only the
/// `latest` checkpoint (the preset's interval is 100) and no periodic evaluation. An episode
/// takes milliseconds, so a test that must act on a running job gives it many episodes and
/// cancels it rather than waiting for a fixed time.
pub(crate) fn short_train(episodes: u64, seed: u64) -> Value {
    crate::fleet_http::tiny_training(seed, episodes, 30)
}

/// How a test app differs from the defaults.
pub(crate) struct Options {
    /// The job runner: the real RL core, or a probe wrapped around it.
    pub runner: Arc<dyn JobRunner>,
    /// Concurrency limit.
    pub workers: usize,
    /// Bearer token.
    pub token: Option<String>,
    /// Reuse this data directory (restart tests).
    pub data_dir: Option<Arc<tempfile::TempDir>>,
    /// The scheduler's safety-net tick.
    pub tick_ms: u64,
    /// Seconds a connection may take to send headers or idle.
    pub header_timeout_secs: u64,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            runner: Arc::new(kerb_service::CoreRunner),
            workers: 1,
            token: None,
            data_dir: None,
            tick_ms: 50,
            header_timeout_secs: 10,
        }
    }
}

/// A running server.
pub(crate) struct TestApp {
    pub address: String,
    pub client: reqwest::Client,
    pub dir: Arc<tempfile::TempDir>,
    pub token: Option<String>,
    shutdown: CancellationToken,
    handle: JoinHandle<anyhow::Result<()>>,
}

/// A server with the real runner on a fresh data directory.
pub(crate) async fn spawn_app() -> TestApp {
    spawn_app_with(Options::default()).await
}

/// A server with `options`.
pub(crate) async fn spawn_app_with(options: Options) -> TestApp {
    init_logging();
    let dir = options
        .data_dir
        .unwrap_or_else(|| Arc::new(tempfile::tempdir().expect("temp dir")));
    let mut config = ServiceConfig::for_data_dir(dir.path());
    config.runner.workers = options.workers;
    config.token = options.token.clone();
    config.runner.lease_secs = 2;
    config.runner.tick_ms = options.tick_ms;
    config.header_timeout_secs = options.header_timeout_secs;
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
    pub(crate) fn url(&self, path: &str) -> String {
        format!("{}{}", self.address, path)
    }

    fn authed(&self, request: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        match &self.token {
            Some(t) => request.bearer_auth(t),
            None => request,
        }
    }

    pub(crate) async fn get(&self, path: &str) -> reqwest::Response {
        self.authed(self.client.get(self.url(path)))
            .send()
            .await
            .expect("request")
    }

    /// GET `path`, read as JSON.
    pub(crate) async fn get_json(&self, path: &str) -> Value {
        self.get(path).await.json().await.expect("JSON body")
    }

    pub(crate) async fn post(&self, path: &str) -> reqwest::Response {
        self.authed(self.client.post(self.url(path)))
            .send()
            .await
            .expect("request")
    }

    pub(crate) async fn delete(&self, path: &str) -> reqwest::Response {
        self.authed(self.client.delete(self.url(path)))
            .send()
            .await
            .expect("request")
    }

    /// POSTs `body` as JSON to `path`.
    pub(crate) async fn post_json(&self, path: &str, body: &Value) -> reqwest::Response {
        self.authed(self.client.post(self.url(path)).json(body))
            .send()
            .await
            .expect("request")
    }

    pub(crate) async fn post_job(&self, body: &Value) -> reqwest::Response {
        self.authed(self.client.post(self.url("/v1/jobs")).json(body))
            .send()
            .await
            .expect("request")
    }

    /// Submits and returns the created job's JSON.
    pub(crate) async fn submit(&self, body: &Value) -> Value {
        let response = self.post_job(body).await;
        assert_eq!(response.status(), 201, "submission refused");
        response.json().await.expect("job json")
    }

    pub(crate) async fn job(&self, id: &str) -> Value {
        self.get_json(&format!("/v1/jobs/{id}")).await
    }

    /// Polls until the job is in one of `statuses`.
    pub(crate) async fn wait_for(&self, id: &str, statuses: &[&str], timeout: Duration) -> Value {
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
    pub(crate) async fn wait_for_episodes(&self, id: &str, n: i64, timeout: Duration) {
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
    pub(crate) async fn rows(&self) -> [i64; 4] {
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

    /// Cancels a job and waits until it is settled as cancelled.
    pub(crate) async fn cancel(&self, id: &str) -> Value {
        let response = self.post(&format!("/v1/jobs/{id}/cancel")).await;
        assert_eq!(response.status(), 200, "cancel refused");
        self.wait_for(id, &["cancelled"], Duration::from_secs(30))
            .await
    }

    /// Episode numbers stored for a job, straight from the database.
    pub(crate) async fn stored_episodes(&self, id: &str) -> Vec<i64> {
        self.episode_column(
            id,
            "SELECT episode FROM episodes WHERE job_id = ? ORDER BY episode",
        )
        .await
    }

    /// One column of a job's stored episodes, in episode order, read straight from SQLite
    /// (`query` selects it for `job_id = ?`).
    pub(crate) async fn episode_column<T>(&self, id: &str, query: &'static str) -> Vec<T>
    where
        T: Send + Unpin + for<'r> sqlx::Decode<'r, sqlx::Sqlite> + sqlx::Type<sqlx::Sqlite>,
        (T,): for<'r> sqlx::FromRow<'r, sqlx::sqlite::SqliteRow>,
    {
        let url = format!("sqlite://{}", self.dir.path().join("kerb.db").display());
        let pool = sqlx::SqlitePool::connect(&url).await.expect("db");
        let rows = sqlx::query_scalar(query)
            .bind(id)
            .fetch_all(&pool)
            .await
            .expect("episodes");
        pool.close().await;
        rows
    }

    /// Graceful shutdown, as on SIGTERM; returns the data directory for a restart.
    pub(crate) async fn stop(self) -> Arc<tempfile::TempDir> {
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
pub(crate) async fn assert_error(response: reqwest::Response, status: u16, code: &str) -> Value {
    assert_eq!(response.status(), status, "status");
    let body: Value = response.json().await.expect("error body is JSON");
    assert_eq!(body["error"]["code"], code, "{body}");
    assert!(body["error"]["message"].is_string(), "{body}");
    body
}

/// The `kerb` binary serving `data_dir` as a child process, so a test can signal or kill it.
pub(crate) struct Server {
    /// The process.
    pub child: Child,
    /// Its base URL.
    pub address: String,
}

impl Server {
    /// Starts `kerb serve` on a free loopback port with a 2 s lease and a 100 ms tick.
    pub(crate) fn start(data_dir: &Path) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_kerb"))
            .args([
                "serve",
                "--bind",
                "127.0.0.1:0",
                "--lease-secs",
                "2",
                "--tick-ms",
                "100",
            ])
            .arg("--data-dir")
            .arg(data_dir)
            .env_remove("KERB_TOKEN")
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("kerb starts");
        let address = kerb_service::testing::listening_address(&mut child);
        Server { child, address }
    }

    /// A job as the server shows it.
    pub(crate) async fn job(&self, client: &reqwest::Client, id: &str) -> Value {
        self.get_json(client, &format!("/v1/jobs/{id}")).await
    }

    /// GET `path` as JSON.
    pub(crate) async fn get_json(&self, client: &reqwest::Client, path: &str) -> Value {
        client
            .get(format!("{}{path}", self.address))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap()
    }

    /// Sends `signal` and waits for the process to end.
    pub(crate) fn signal_and_wait(&mut self, signal: libc::c_int) -> std::process::ExitStatus {
        // SAFETY: kill(2) on our own child's pid, which it keeps until we wait for it.
        assert_eq!(
            unsafe { libc::kill(self.child.id() as libc::pid_t, signal) },
            0
        );
        self.child.wait().unwrap()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
