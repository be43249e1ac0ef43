//! `/v1/experiments` against a real server on SQLite: a spec that cannot run is a 422 naming
//! its field, an unknown experiment a 404, a cancel stops the experiment's jobs and makes no
//! more, a resume resumes them, a delete leaves nothing, and an extension trains only its new
//! seeds and reports every seed. (The whole experiment on the fleet, killed and compared with the local run, is in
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

/// One arm of short kerb-preset runs on `seeds`, played on two test tracks.
fn short_spec(seeds: Value) -> Value {
    json!({
        "name": "short", "seeds": seeds, "episodes": 2,
        "arms": [{"name": "a", "preset": "kerb", "set": {
            "eval_interval": 2, "checkpoint_interval": 2, "eval_episodes": 2,
            "policy": "best", "learning_starts": 50}}],
        "evaluation": {"tracks": [{"set": "test", "episodes": 2}]},
    })
}

impl crate::helpers::TestApp {
    /// Submits an experiment and polls it until it has succeeded.
    async fn run_experiment(&self, spec: &Value) -> Value {
        let response = self.post_json("/v1/experiments", spec).await;
        assert_eq!(response.status(), 201);
        let created: Value = response.json().await.unwrap();
        let path = format!("/v1/experiments/{}", created["id"].as_str().unwrap());
        let deadline = std::time::Instant::now() + Duration::from_secs(180);
        loop {
            let shown = self.get_json(&path).await;
            if shown["status"] == "succeeded" {
                return shown;
            }
            assert_eq!(shown["status"], "running", "{shown}");
            assert!(std::time::Instant::now() < deadline, "{shown}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

#[tokio::test]
async fn an_extension_trains_its_new_seeds_only_and_reports_every_seed() {
    let app = spawn_app().await;
    let first = app.run_experiment(&short_spec(json!([0]))).await;
    let first_id = first["id"].as_str().unwrap();
    let refused = [
        (
            json!({"name": "x", "extends": "nope", "seeds": [1]}),
            "extends",
        ),
        (
            json!({"name": "x", "extends": first_id, "seeds": [0]}),
            "seeds",
        ),
        (
            json!({"name": "x", "extends": first_id, "seeds": [1], "episodes": 3}),
            "episodes",
        ),
    ];
    for (body, field) in refused {
        let error = assert_error(
            app.post_json("/v1/experiments", &body).await,
            422,
            "invalid_field",
        )
        .await;
        assert_eq!(error["error"]["field"], field, "{error}");
    }
    let more = json!({"name": "more", "extends": first_id, "seeds": [1]});
    let more = app.run_experiment(&more).await;
    assert_eq!(more["spec"]["extended_seeds"], json!([0]));
    assert_eq!(more["spec"]["arms"], first["spec"]["arms"]);
    let seeds: Vec<&Value> = more["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| &r["seed"])
        .collect();
    assert_eq!(seeds, [0, 1]);
    assert_eq!(
        more["runs"][0]["training"], first["runs"][0]["training"],
        "seed 0 is the first experiment's run"
    );
    assert_eq!(more["summary"]["runs_done"], 2);
    let runs = &more["summary"]["arms"][0]["runs"];
    assert_eq!(runs[0], first["summary"]["arms"][0]["runs"][0]);
    assert_eq!(runs[1]["seed"], 1);
    // Three trainings would mean seed 0 trained again.
    let jobs = app.get_json("/v1/jobs").await["jobs"]
        .as_array()
        .unwrap()
        .clone();
    let trainings = jobs.iter().filter(|j| j["kind"] == "train").count();
    assert_eq!((jobs.len(), trainings), (4, 2));

    // The earlier experiment's runs are the extension's too: it goes only after it.
    let first_path = format!("/v1/experiments/{first_id}");
    let error = assert_error(app.delete(&first_path).await, 409, "invalid_state").await;
    assert!(
        error["error"]["message"]
            .as_str()
            .unwrap()
            .contains("extends it"),
        "{error}"
    );
    let more_path = format!("/v1/experiments/{}", more["id"].as_str().unwrap());
    assert_eq!(app.delete(&more_path).await.status(), 204);
    let left = app.get_json("/v1/jobs").await["jobs"]
        .as_array()
        .unwrap()
        .len();
    assert_eq!(left, 2, "the earlier experiment's jobs stay");
    assert_eq!(app.delete(&first_path).await.status(), 204);
    assert_eq!(app.get_json("/v1/jobs").await["jobs"], json!([]));
    app.stop().await;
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
    // A distil-K arm sharing the job of an arm that does not distil as it does.
    let mut distil = long_spec();
    distil["arms"] = json!([{"name": "a", "preset": "seed"},
        {"name": "b", "preset": "seed", "set": {"policy": "distil-2"}}]);
    let error = assert_error(post(distil).await, 422, "invalid_field").await;
    assert_eq!(error["error"]["field"], "arms[1].set.policy");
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
    for action in ["cancel", "resume"] {
        let path = format!("/v1/experiments/nope/{action}");
        assert_error(app.post(&path).await, 404, "not_found").await;
    }
    assert_error(app.delete("/v1/experiments/nope").await, 404, "not_found").await;
    app.stop().await;
}

#[tokio::test]
async fn a_cancelled_experiment_stops_its_jobs_resumes_them_and_is_deleted_whole() {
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

    // Resumed, its trainings go on from their checkpoints; deleted, it leaves nothing.
    let resumed: Value = app
        .post(&format!("/v1/experiments/{id}/resume"))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(resumed["status"], "running", "{resumed}");
    app.wait_for(&trainings[0], &["running"], Duration::from_secs(60))
        .await;
    let path = format!("/v1/experiments/{id}");
    assert_error(app.delete(&path).await, 409, "invalid_state").await;
    app.post(&format!("{path}/cancel")).await;
    for training in &trainings {
        app.wait_for(training, &["cancelled"], Duration::from_secs(60))
            .await;
    }
    assert_eq!(app.delete(&path).await.status(), 204);
    assert_error(app.get(&path).await, 404, "not_found").await;
    assert_eq!(app.get_json("/v1/jobs").await["jobs"], json!([]));
    app.stop().await;
}
