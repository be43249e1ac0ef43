//! `/v1/experiments` against a real server on SQLite: a spec that cannot run is a 422 naming
//! its field, an unknown experiment a 404, and a cancel stops the experiment's jobs and makes
//! no more. (The whole experiment on the fleet, killed and compared with the local run, is in
//! `tests/cluster.rs`.)

use crate::helpers::{assert_error, spawn_app};
use serde_json::{Value, json};
use std::time::Duration;

/// One arm, two seeds, runs far longer than the test.
fn long_spec() -> Value {
    json!({
        "name": "long", "seeds": [0, 1], "episodes": 1000,
        "arms": [{"name": "a", "preset": "seed"}],
        "evaluation": {"tracks": [{"set": "test", "episodes": 2}]},
    })
}

#[tokio::test]
async fn a_spec_that_cannot_run_is_refused_with_its_field_named() {
    let app = spawn_app().await;
    let post = |body: Value| {
        let app = &app;
        async move { app.post_json("/v1/experiments", &body).await }
    };
    let mut twice = long_spec();
    twice["arms"] = json!([{"name": "a", "preset": "seed"}, {"name": "a", "preset": "kerb"}]);
    let error = assert_error(post(twice).await, 422, "invalid_field").await;
    assert_eq!(error["error"]["field"], "arms[1].name");
    let mut gamma = long_spec();
    gamma["arms"][0]["set"] = json!({"gamma": 2});
    let error = assert_error(post(gamma).await, 422, "invalid_field").await;
    assert_eq!(error["error"]["field"], "arms[0].set.gamma");
    let mut decision = long_spec();
    decision["decision"] = json!({"adopt": "a", "over": "b"});
    let error = assert_error(post(decision).await, 422, "invalid_field").await;
    assert_eq!(error["error"]["field"], "decision.over");
    let mut null = long_spec();
    null["decision"] = Value::Null;
    let error = assert_error(post(null).await, 422, "invalid_field").await;
    assert_eq!(error["error"]["field"], "decision");
    let mut unknown = long_spec();
    unknown["sedes"] = json!([1]);
    assert_error(post(unknown).await, 422, "invalid_body").await;
    assert_eq!(
        app.get_json("/v1/experiments").await,
        json!({"experiments": []})
    );
    assert_eq!(
        app.get_json("/v1/jobs").await["jobs"],
        json!([]),
        "no job was made"
    );
    assert_error(app.get("/v1/experiments/nope").await, 404, "not_found").await;
    app.stop().await;
}

#[tokio::test]
async fn a_cancelled_experiment_stops_its_jobs_and_makes_no_more() {
    let app = spawn_app().await;
    let response = app.post_json("/v1/experiments", &long_spec()).await;
    assert_eq!(response.status(), 201);
    let created: Value = response.json().await.unwrap();
    let id = created["id"].as_str().unwrap().to_string();
    assert_eq!(created["status"], "running");
    let trainings: Vec<String> = created["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["training"]["id"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(trainings.len(), 2, "{created}");
    app.wait_for(&trainings[0], &["running"], Duration::from_secs(60))
        .await;

    let cancelled: Value = app
        .post(&format!("/v1/experiments/{id}/cancel"))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(cancelled["status"], "cancelled");
    for training in &trainings {
        app.wait_for(training, &["cancelled"], Duration::from_secs(60))
            .await;
    }
    let shown = app.get_json(&format!("/v1/experiments/{id}")).await;
    assert_eq!(shown["status"], "cancelled");
    assert_eq!(shown["summary"]["runs_done"], 0);
    assert_eq!(
        app.get_json("/v1/jobs").await["jobs"]
            .as_array()
            .unwrap()
            .len(),
        2
    );
    let listed = app.get_json("/v1/experiments").await;
    assert_eq!(listed["experiments"][0]["id"], id.as_str());
    assert_eq!(listed["experiments"][0]["runs_total"], 2);
    app.stop().await;
}
