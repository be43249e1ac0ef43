//! Talking to a kerb API over HTTP from tests that start their own processes or containers
//! (`tests/cluster.rs`, `tests/container.rs`): submitting a job, and polling with a deadline.

use serde_json::Value;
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
