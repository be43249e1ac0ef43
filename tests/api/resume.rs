//! Exact resume by every stop route: a client's cancel then resume, the server stopped by
//! SIGTERM or killed by SIGKILL and started again, and a lease lost to another worker. Each
//! interrupted job ends with the same episodes (every column but wall time) and the same final
//! checkpoint as the same job run without interruption.

use crate::helpers::{Server, TestApp, spawn_app, tiny_train};
use kerb_agent::checkpoint::{CheckpointContents, contents};
use serde_json::{Value, json};
use std::path::Path;
use std::time::{Duration, Instant};

const WAIT: Duration = Duration::from_secs(120);
/// Enough episodes that a test polling every few milliseconds stops the job well before its end.
const EPISODES: u64 = 30;

/// The tiny training job, long enough to be stopped while it runs.
fn body() -> Value {
    let mut body = tiny_train();
    body["hyperparameters"]["episodes"] = json!(EPISODES);
    body
}

/// What an interrupted job must end with.
#[derive(Debug, PartialEq)]
struct Finish {
    /// The stored episodes as the API serves them, without wall time.
    episodes: Vec<Value>,
    /// The final `latest` checkpoint.
    checkpoint: CheckpointContents,
}

impl Finish {
    /// Reads a finished job's episodes page (`GET /v1/jobs/{id}/episodes`) and its checkpoint
    /// from the data directory.
    fn of(data_dir: &Path, id: &str, page: &Value) -> Finish {
        let episodes = page["episodes"]
            .as_array()
            .expect("an episodes page")
            .iter()
            .cloned()
            .map(|mut e| {
                e.as_object_mut().unwrap().remove("wall_time_s");
                e
            })
            .collect();
        let latest = data_dir.join(format!("jobs/{id}/checkpoints/latest.safetensors"));
        Finish {
            episodes,
            checkpoint: contents(&latest).expect("a readable final checkpoint"),
        }
    }
}

async fn finish_in_process(app: &TestApp, id: &str) -> Finish {
    let done = app.wait_for(id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let page = app.get_json(&format!("/v1/jobs/{id}/episodes")).await;
    Finish::of(app.dir.path(), id, &page)
}

/// A fresh server and the job submitted to it.
async fn app_with_job() -> (TestApp, String) {
    let app = spawn_app().await;
    let id = app.submit(&body()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    (app, id)
}

/// The same job never interrupted.
async fn uninterrupted() -> Finish {
    let (app, id) = app_with_job().await;
    let finish = finish_in_process(&app, &id).await;
    assert_eq!(finish.episodes.len() as u64, EPISODES);
    app.stop().await;
    finish
}

#[tokio::test]
async fn a_cancelled_job_resumed_equals_an_uninterrupted_one() {
    let (app, id) = app_with_job().await;
    app.wait_for_episodes(&id, 2, WAIT).await;
    let cancelled = app.cancel(&id).await;
    assert!(cancelled["progress"]["episodes_done"].as_u64().unwrap() < EPISODES);
    assert_eq!(
        app.post(&format!("/v1/jobs/{id}/resume")).await.status(),
        200
    );
    let finish = finish_in_process(&app, &id).await;
    app.stop().await;
    assert_eq!(finish, uninterrupted().await);
}

#[tokio::test]
async fn a_job_whose_lease_was_lost_resumes_exactly() {
    let (app, id) = app_with_job().await;
    app.wait_for_episodes(&id, 2, WAIT).await;
    // Another worker takes the lease. This one's next heartbeat finds it gone and stops its
    // run; the thief never heartbeats, so the lease expires and the job comes back here.
    let url = format!("sqlite://{}", app.dir.path().join("kerb.db").display());
    let pool = sqlx::SqlitePool::connect(&url).await.unwrap();
    let stolen = sqlx::query("UPDATE jobs SET lease_owner = 'another-worker' WHERE id = ?")
        .bind(&id)
        .execute(&pool)
        .await
        .unwrap();
    assert_eq!(stolen.rows_affected(), 1);
    pool.close().await;
    let finish = finish_in_process(&app, &id).await;
    let job = app.job(&id).await;
    assert!(job["attempts"].as_i64().unwrap() >= 2, "{job}");
    app.stop().await;
    assert_eq!(finish, uninterrupted().await);
}

#[tokio::test]
async fn a_server_stopped_or_killed_mid_run_resumes_its_job_exactly() {
    let reference = uninterrupted().await;
    let client = reqwest::Client::new();
    for signal in [libc::SIGTERM, libc::SIGKILL] {
        let dir = tempfile::tempdir().unwrap();
        let mut first = Server::start(dir.path());
        let job: Value = client
            .post(format!("{}/v1/jobs", first.address))
            .json(&body())
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let id = job["id"].as_str().unwrap().to_string();
        let deadline = Instant::now() + WAIT;
        loop {
            let job = first.job(&client, &id).await;
            if job["progress"]["episodes_done"].as_i64().unwrap() >= 2 {
                break;
            }
            assert!(
                job["status"] != "failed" && Instant::now() < deadline,
                "{job}"
            );
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        let status = first.signal_and_wait(signal);
        // SIGTERM drains: the job goes back to the queue and the server exits cleanly.
        assert!(signal == libc::SIGKILL || status.success(), "{status}");

        let second = Server::start(dir.path());
        let deadline = Instant::now() + WAIT;
        let done = loop {
            let job = second.job(&client, &id).await;
            if matches!(job["status"].as_str(), Some("succeeded" | "failed")) {
                break job;
            }
            assert!(Instant::now() < deadline, "{job}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        assert_eq!(done["status"], "succeeded", "{done}");
        assert!(
            done["attempts"].as_i64().unwrap() >= 2,
            "signal {signal}: {done}"
        );
        let page = second
            .get_json(&client, &format!("/v1/jobs/{id}/episodes"))
            .await;
        assert_eq!(
            Finish::of(dir.path(), &id, &page),
            reference,
            "signal {signal}"
        );
    }
}
