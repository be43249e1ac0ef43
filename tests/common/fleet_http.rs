//! Driving a fleet from tests that start their own processes or containers
//! (`tests/cluster.rs`, `tests/container.rs`, `tests/faults.rs`, `tests/chaos.rs`, and the
//! API suite's short jobs): a tiny training job, submitting it, polling with a deadline, and
//! the store's checks every fleet test makes (each job succeeded, each episode stored once).

use kerb_service::jobs::JobStatus;
use kerb_service::store::Store;
use serde_json::{Value, json};
use std::time::{Duration, Instant};

/// Submits a job to the API at `base`; its id.
pub(crate) async fn submit(client: &reqwest::Client, base: &str, body: &Value) -> String {
    let response = client
        .post(format!("{base}/v1/jobs"))
        .json(body)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 201);
    let job: Value = response.json().await.unwrap();
    job["id"].as_str().unwrap().to_string()
}

/// Polls until `check` gives a value, or panics with `what` after `limit`.
pub(crate) async fn wait_until<T, F, Fut>(what: &str, limit: Duration, mut check: F) -> T
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Option<T>>,
{
    let start = Instant::now();
    loop {
        if let Some(value) = check().await {
            return value;
        }
        assert!(start.elapsed() < limit, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// A training job of the seed preset with `episodes` episodes of up to `frames` frames,
/// learning from its 8th decision on batches of 4: a fraction of a second per episode, and
/// about 1.9 MB of artifacts per episode (its `latest` checkpoint and replay segment).
pub(crate) fn tiny_training(seed: u64, episodes: u64, frames: u64) -> Value {
    json!({
        "kind": "train",
        "preset": "seed",
        "seed": seed,
        "episodes": episodes,
        "hyperparameters": {
            "max_episode_steps": frames, "batch_size": 4, "buffer_size": 512, "learning_starts": 8
        }
    })
}

/// Waits until every job of `ids` has succeeded (panicking on one that failed); the time it
/// took.
pub(crate) async fn wait_all_succeeded(store: &Store, ids: &[String], limit: Duration) -> Duration {
    let started = Instant::now();
    wait_until("every job to succeed", limit, || async {
        let mut done = 0;
        for id in ids {
            let row = store.job(id).await.ok()??;
            assert_ne!(row.status, JobStatus::Failed, "{row:?}");
            done += usize::from(row.status == JobStatus::Succeeded);
        }
        (done == ids.len()).then_some(())
    })
    .await;
    started.elapsed()
}

/// Asserts that job `id` stored each of its `episodes` episodes once, in order.
pub(crate) async fn assert_each_episode_once(store: &Store, id: &str, episodes: u64) {
    let numbers: Vec<u64> = store
        .episodes(id)
        .await
        .unwrap()
        .iter()
        .map(|e| e.episode)
        .collect();
    assert_eq!(
        numbers,
        (0..episodes).collect::<Vec<_>>(),
        "job {id}: each episode once"
    );
}
