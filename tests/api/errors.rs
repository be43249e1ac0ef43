//! Every refusal answers with the JSON error shape, the right status and code, and stores
//! nothing.

use crate::helpers::{Options, TestApp, assert_error, short_train, spawn_app, spawn_app_with};
use serde_json::{Value, json};
use std::time::Duration;

async fn post_raw(app: &TestApp, body: &str, content_type: Option<&str>) -> reqwest::Response {
    let mut request = app.client.post(app.url("/v1/jobs")).body(body.to_string());
    if let Some(ct) = content_type {
        request = request.header("content-type", ct);
    }
    request.send().await.expect("request")
}

#[tokio::test]
async fn malformed_bodies_get_json_errors_and_store_nothing() {
    let app = spawn_app().await;
    let cases: [(&str, Option<&str>, u16, &str); 5] = [
        (
            "{\"kind\": ",
            Some("application/json"),
            400,
            "malformed_json",
        ),
        ("not json", Some("application/json"), 400, "malformed_json"),
        (
            "{\"kind\": \"train\"} trailing",
            Some("application/json"),
            400,
            "malformed_json",
        ),
        ("{\"kind\": \"train\"}", None, 415, "unsupported_media_type"),
        ("[1, 2]", Some("application/json"), 422, "invalid_body"),
    ];
    for (body, ct, status, code) in cases {
        assert_error(post_raw(&app, body, ct).await, status, code).await;
    }
    assert_eq!(app.rows().await, [0; 4]);
}

#[tokio::test]
async fn bad_fields_are_named() {
    let app = spawn_app().await;
    let cases = [
        (
            json!({"kind": "train", "colour": "red"}),
            "unknown_field",
            "colour",
        ),
        (json!({"kind": "sleep"}), "invalid_field", "kind"),
        (json!({}), "invalid_field", "kind"),
        (
            json!({"kind": "train", "seed": "one"}),
            "invalid_field",
            "seed",
        ),
        (
            json!({"kind": "train", "priority": 99999}),
            "invalid_field",
            "priority",
        ),
        (
            json!({"kind": "train", "preset": "fast"}),
            "invalid_field",
            "preset",
        ),
        (
            json!({"kind": "train", "record": true}),
            "invalid_field",
            "record",
        ),
        (
            json!({"kind": "train", "hyperparameters": {"gamma": 1.5}}),
            "invalid_hyperparameter",
            "gamma",
        ),
        (
            json!({"kind": "train", "hyperparameters": {"batch_size": 0}}),
            "invalid_hyperparameter",
            "batch_size",
        ),
        (
            json!({"kind": "train", "hyperparameters": {"lr": 0.1}}),
            "unknown_hyperparameter",
            "lr",
        ),
        (
            json!({"kind": "train", "hyperparameters": 3}),
            "invalid_field",
            "hyperparameters",
        ),
        (
            json!({"kind": "train", "episodes": 0}),
            "invalid_hyperparameter",
            "episodes",
        ),
        (json!({"kind": "eval"}), "invalid_field", "checkpoint"),
        (
            json!({"kind": "eval", "rules": "seed-train",
                "checkpoint": {"job_id": "x", "which": "latest"}}),
            "invalid_field",
            "rules",
        ),
        (
            json!({"kind": "eval", "checkpoint": {"job_id": "x", "which": "latest"},
                "hyperparameters": {"gamma": 0.9}}),
            "unknown_hyperparameter",
            "gamma",
        ),
        (
            json!({"kind": "eval", "checkpoint": {"job_id": "x", "which": "latest"},
                "hyperparameters": {"action_repeat": 0}}),
            "invalid_hyperparameter",
            "action_repeat",
        ),
        (
            json!({"kind": "eval", "checkpoint": {"job_id": "x", "which": "latest"},
                "hyperparameters": {"max_episode_steps": -3}}),
            "invalid_hyperparameter",
            "max_episode_steps",
        ),
        (
            json!({"kind": "train", "hyperparameters": {"policy": "distil-1"}}),
            "invalid_hyperparameter",
            "policy",
        ),
        (
            json!({"kind": "train", "episodes": 1, "hyperparameters": {"episodes": 0}}),
            "invalid_field",
            "episodes",
        ),
        (
            json!({"kind": "train", "submission_id": "é".repeat(129)}),
            "invalid_field",
            "submission_id",
        ),
        (
            json!({"kind": "train", "ensemble": []}),
            "invalid_field",
            "ensemble",
        ),
        (
            json!({"kind": "eval", "checkpoint": {"job_id": "x", "which": "latest"},
                "ensemble": vec![json!({"job_id": "x", "which": "latest"}); 16]}),
            "invalid_field",
            "ensemble",
        ),
        (
            json!({"kind": "eval", "checkpoint": {"job_id": "x", "which": "latest"},
                "ensemble": [{"job_id": "x", "which": -1}]}),
            "invalid_field",
            "ensemble",
        ),
    ];
    for (body, code, field) in cases {
        let error = assert_error(app.post_job(&body).await, 422, code).await;
        assert_eq!(error["error"]["field"], field, "{body}");
    }
    assert_eq!(app.rows().await, [0; 4]);
}

#[tokio::test]
async fn oversized_bodies_are_413() {
    let app = spawn_app().await;
    let big = format!(
        "{{\"kind\": \"train\", \"submission_id\": \"{}\"}}",
        "x".repeat(100_000)
    );
    assert_error(
        post_raw(&app, &big, Some("application/json")).await,
        413,
        "payload_too_large",
    )
    .await;
    assert_eq!(app.rows().await, [0; 4]);
}

#[tokio::test]
async fn unknown_ids_routes_and_methods() {
    let app = spawn_app().await;
    for path in [
        "/v1/jobs/nope",
        "/v1/jobs/nope/episodes",
        "/v1/jobs/nope/summary",
        "/v1/jobs/nope/events",
        "/v1/jobs/nope/checkpoints",
        "/v1/jobs/nope/curve.png",
        "/v1/jobs/nope/curve.svg",
        "/v1/jobs/nope/replay.gif",
        "/v1/checkpoints/nope",
        "/v2/anything",
    ] {
        assert_error(app.get(path).await, 404, "not_found").await;
    }
    for path in ["/v1/jobs/nope/cancel", "/v1/jobs/nope/resume"] {
        assert_error(app.post(path).await, 404, "not_found").await;
    }
    assert_error(app.delete("/v1/jobs/nope").await, 404, "not_found").await;
    assert_error(app.delete("/v1/jobs").await, 405, "method_not_allowed").await;
    let eval = json!({"kind": "eval", "checkpoint": {"job_id": "nope", "which": "latest"}});
    let error = assert_error(app.post_job(&eval).await, 404, "not_found").await;
    assert_eq!(error["error"]["field"], "checkpoint.job_id");
    assert_eq!(app.rows().await, [0; 4]);
}

/// A refused ensemble member names its place in the list, and the checkpoints staged before
/// it are removed again: no job row, no files.
#[tokio::test]
async fn a_refused_ensemble_member_leaves_nothing() {
    let app = spawn_app().await;
    let id = app.submit(&short_train(1, 0)).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let done = app
        .wait_for(&id, &["succeeded", "failed"], Duration::from_secs(120))
        .await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let latest = json!({"job_id": id, "which": "latest"});
    let cases = [
        (
            json!([latest, {"job_id": "nope", "which": "latest"}]),
            404,
            "not_found",
            "ensemble[1].job_id",
        ),
        (
            json!([{"job_id": id, "which": 999}]),
            409,
            "checkpoint_unavailable",
            "ensemble[0].which",
        ),
    ];
    for (ensemble, status, code, field) in cases {
        let eval = json!({"kind": "eval", "checkpoint": latest, "ensemble": ensemble});
        let error = assert_error(app.post_job(&eval).await, status, code).await;
        assert_eq!(error["error"]["field"], field, "{ensemble}");
    }
    assert_eq!(app.rows().await[0], 1, "only the training job");
    // The job's working directory and its keys in the (local) artifact store.
    for dir in ["jobs", "artifacts/jobs"] {
        let jobs: Vec<_> = std::fs::read_dir(app.dir.path().join(dir))
            .unwrap()
            .map(|entry| entry.unwrap().file_name())
            .collect();
        assert_eq!(jobs, [id.as_str()], "no staged checkpoint is left in {dir}");
    }
    app.stop().await;
}

#[tokio::test]
async fn bad_queries_are_400() {
    let app = spawn_app().await;
    for (query, field) in [
        ("limit=0", "limit"),
        ("limit=abc", "limit"),
        ("status=sleeping", "status"),
        ("kind=walk", "kind"),
        ("colour=red", "colour"),
        ("status=queued&status=running", "status"),
    ] {
        let error = assert_error(
            app.get(&format!("/v1/jobs?{query}")).await,
            400,
            "invalid_query",
        )
        .await;
        assert_eq!(error["error"]["field"], field);
    }
    // A well-formed cursor naming no job (deleted, or never there) is a 404, like a path.
    let error = assert_error(app.get("/v1/jobs?cursor=nope").await, 404, "not_found").await;
    assert_eq!(error["error"]["field"], "cursor");
    // The same rule on every route, before the handler looks for the job.
    let id = "00000000-0000-0000-0000-000000000000";
    for path in [
        format!("/v1/jobs/{id}?verbose=1"),
        "/v1/jobs.csv?verbose=1".to_string(),
        format!("/v1/jobs/{id}/checkpoints?verbose=1"),
        format!("/v1/jobs/{id}/episodes?format=csv&verbose=1"),
        "/healthz?verbose=1".to_string(),
    ] {
        let error = assert_error(app.get(&path).await, 400, "invalid_query").await;
        assert_eq!(error["error"]["field"], "verbose", "{path}");
    }
    let error = assert_error(
        app.get(&format!("/v1/jobs/{id}/episodes?format=csv&format=json"))
            .await,
        400,
        "invalid_query",
    )
    .await;
    assert_eq!(error["error"]["field"], "format");
}

#[tokio::test]
async fn odd_paths_get_json_errors() {
    let app = spawn_app().await;
    assert_error(app.get("/v1/jobs/%FF%FE").await, 400, "invalid_path").await;
    let long = format!("/v1/jobs/{}", "a".repeat(10_000));
    assert_error(app.get(&long).await, 414, "uri_too_long").await;
    assert_error(app.get("/v1/jobs/ok").await, 404, "not_found").await;
}

#[tokio::test]
async fn wrong_states_are_409_and_change_nothing() {
    let app = spawn_app().await;
    // Runs until cancelled at the end, keeping the second job queued meanwhile.
    let blocker = app.submit(&short_train(100_000, 0)).await;
    let blocker_id = blocker["id"].as_str().unwrap();
    app.wait_for(blocker_id, &["running"], Duration::from_secs(30))
        .await;
    let queued = app.submit(&short_train(2, 2)).await;
    let id = queued["id"].as_str().unwrap();

    assert_error(
        app.post(&format!("/v1/jobs/{id}/resume")).await,
        409,
        "invalid_state",
    )
    .await;
    assert_error(
        app.delete(&format!("/v1/jobs/{id}")).await,
        409,
        "invalid_state",
    )
    .await;
    assert_error(
        app.delete(&format!("/v1/jobs/{blocker_id}")).await,
        409,
        "invalid_state",
    )
    .await;
    assert_error(
        app.get(&format!("/v1/jobs/{id}/summary")).await,
        409,
        "invalid_state",
    )
    .await;
    let eval = json!({"kind": "eval", "checkpoint": {"job_id": id, "which": "best"}});
    assert_error(app.post_job(&eval).await, 409, "checkpoint_unavailable").await;

    let cancelled = app.post(&format!("/v1/jobs/{id}/cancel")).await;
    assert_eq!(cancelled.status(), 200);
    assert_eq!(app.job(id).await["status"], "cancelled");
    assert_error(
        app.post(&format!("/v1/jobs/{id}/cancel")).await,
        409,
        "invalid_state",
    )
    .await;
    assert_eq!(
        app.rows().await[0],
        2,
        "no job was added by a refused request"
    );
    app.cancel(blocker_id).await;
    app.stop().await;
}

#[tokio::test]
async fn submission_ids_are_idempotent() {
    let app = spawn_app().await;
    let mut body = short_train(1, 0);
    body["submission_id"] = json!("abc");
    let first = app.submit(&body).await;
    let again = app.post_job(&body).await;
    assert_eq!(again.status(), 200);
    let again: Value = again.json().await.unwrap();
    assert_eq!(again["id"], first["id"]);
    let mut different = body.clone();
    different["episodes"] = json!(2);
    let error = assert_error(app.post_job(&different).await, 409, "submission_conflict").await;
    assert_eq!(error["error"]["field"], "submission_id");
    assert_eq!(app.rows().await[0], 1);
    app.stop().await;
}

#[tokio::test]
async fn a_configured_token_guards_v1_only() {
    let app = spawn_app_with(Options {
        token: Some("s3cret".into()),
        ..Options::default()
    })
    .await;
    let bare = app.client.get(app.url("/v1/jobs")).send().await.unwrap();
    assert_error(bare, 401, "unauthorized").await;
    let wrong = app
        .client
        .get(app.url("/v1/jobs"))
        .bearer_auth("guess")
        .send()
        .await
        .unwrap();
    assert_error(wrong, 401, "unauthorized").await;
    let submit = app
        .client
        .post(app.url("/v1/jobs"))
        .json(&json!({"kind": "train"}))
        .send()
        .await
        .unwrap();
    assert_error(submit, 401, "unauthorized").await;
    assert_eq!(app.get("/v1/jobs").await.status(), 200);
    let health = app.client.get(app.url("/healthz")).send().await.unwrap();
    assert_eq!(health.status(), 200);
    assert_eq!(app.rows().await, [0; 4]);
}

#[tokio::test]
async fn odd_inputs_never_cause_a_server_error() {
    let app = spawn_app().await;
    let bodies = [
        "null",
        "0",
        "\"train\"",
        "{\"kind\": null}",
        "{\"kind\": [\"train\"]}",
        "{\"kind\": \"train\", \"seed\": 1e400}",
        "{\"kind\": \"train\", \"seed\": 18446744073709551616}",
        "{\"kind\": \"eval\", \"checkpoint\": {\"job_id\": 5, \"which\": -1}}",
        "{\"kind\": \"eval\", \"checkpoint\": {\"job_id\": \"x\", \"which\": \"latest\", \"extra\": 1}}",
        "{\"kind\": \"train\", \"hyperparameters\": {\"max_grad_norm\": \"NaN\"}}",
        "{\"kind\": \"train\", \"hyperparameters\": {\"preprocess\": {}}}",
        "{\"kind\": \"train\", \"submission_id\": \"\"}",
        "\u{feff}{}",
    ];
    for body in bodies {
        let response = post_raw(&app, body, Some("application/json")).await;
        let status = response.status().as_u16();
        assert!((400..500).contains(&status), "{body} → {status}");
        let json: Value = response.json().await.expect("json error");
        assert!(json["error"]["code"].is_string(), "{body}");
    }
    assert_eq!(app.rows().await, [0; 4]);
}
