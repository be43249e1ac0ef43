//! The scheduler's mechanics with a scripted runner of exact timing: concurrency limit,
//! priority order, cancel and resume, graceful restart, SSE, pagination and exports.

use crate::helpers::{Options, ScriptedRunner, assert_error, spawn_app_with};
use serde_json::{Value, json};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(15);

fn train(episodes: u64, seed: u64) -> Value {
    json!({"kind": "train", "episodes": episodes, "seed": seed})
}

#[tokio::test]
async fn the_concurrency_limit_holds() {
    let runner = ScriptedRunner::new(Duration::from_millis(40));
    let app = spawn_app_with(Options {
        runner: runner.clone(),
        max_jobs: 2,
        ..Options::default()
    })
    .await;
    let mut ids = Vec::new();
    for seed in 0..5 {
        ids.push(
            app.submit(&train(3, seed)).await["id"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    }
    for id in &ids {
        let job = app.wait_for(id, &["succeeded"], WAIT).await;
        assert_eq!(job["progress"]["episodes_done"], 3);
    }
    assert_eq!(
        runner.peak.load(Ordering::SeqCst),
        2,
        "two at once, never more"
    );
    app.stop().await;
}

#[tokio::test]
async fn higher_priority_runs_first_then_fifo() {
    let runner = ScriptedRunner::new(Duration::from_millis(100));
    let app = spawn_app_with(Options {
        runner: runner.clone(),
        ..Options::default()
    })
    .await;
    let blocker = app.submit(&train(2, 100)).await;
    app.wait_for(blocker["id"].as_str().unwrap(), &["running"], WAIT)
        .await;
    let mut ids = Vec::new();
    for (seed, priority) in [(1, 0), (2, 0), (3, 5)] {
        let body = json!({"kind": "train", "episodes": 1, "seed": seed, "priority": priority});
        ids.push(app.submit(&body).await["id"].as_str().unwrap().to_string());
    }
    for id in &ids {
        app.wait_for(id, &["succeeded"], WAIT).await;
    }
    assert_eq!(*runner.started.lock().unwrap(), [100, 3, 1, 2]);
    app.stop().await;
}

#[tokio::test]
async fn cancel_then_resume_continues_from_the_checkpoint() {
    let app = spawn_app_with(Options {
        runner: ScriptedRunner::new(Duration::from_millis(60)),
        ..Options::default()
    })
    .await;
    let id = app.submit(&train(8, 0)).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    app.wait_for_episodes(&id, 2, WAIT).await;
    assert_eq!(
        app.post(&format!("/v1/jobs/{id}/cancel")).await.status(),
        200
    );
    let cancelled = app.wait_for(&id, &["cancelled"], WAIT).await;
    let done = cancelled["progress"]["episodes_done"].as_i64().unwrap();
    assert!((2..8).contains(&done), "stopped early: {done}");
    assert_eq!(
        app.post(&format!("/v1/jobs/{id}/resume")).await.status(),
        200
    );
    let finished = app.wait_for(&id, &["succeeded"], WAIT).await;
    assert_eq!(finished["attempts"], 2);
    assert_eq!(app.stored_episodes(&id).await, (0..8).collect::<Vec<i64>>());
    app.stop().await;
}

#[tokio::test]
async fn a_graceful_restart_requeues_and_resumes_without_duplicates() {
    let runner = ScriptedRunner::new(Duration::from_millis(60));
    let app = spawn_app_with(Options {
        runner: runner.clone(),
        ..Options::default()
    })
    .await;
    let id = app.submit(&train(10, 0)).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    app.wait_for_episodes(&id, 2, WAIT).await;
    let dir = app.stop().await;

    let again = spawn_app_with(Options {
        runner: ScriptedRunner::new(Duration::from_millis(20)),
        data_dir: Some(Arc::clone(&dir)),
        ..Options::default()
    })
    .await;
    let job = again.wait_for(&id, &["succeeded"], WAIT).await;
    assert_eq!(job["attempts"], 2, "claimed again after the restart");
    assert_eq!(
        again.stored_episodes(&id).await,
        (0..10).collect::<Vec<i64>>()
    );
    again.stop().await;
}

#[tokio::test]
async fn events_stream_until_the_job_finishes() {
    let app = spawn_app_with(Options {
        runner: ScriptedRunner::new(Duration::from_millis(30)),
        ..Options::default()
    })
    .await;
    let blocker = app.submit(&train(3, 9)).await;
    let id = app.submit(&train(2, 0)).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let response = app.get(&format!("/v1/jobs/{id}/events")).await;
    assert_eq!(response.status(), 200);
    assert!(
        response.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/event-stream")
    );
    let mut body = String::new();
    let mut response = response;
    let read = tokio::time::timeout(WAIT, async {
        while let Some(chunk) = response.chunk().await.unwrap() {
            body.push_str(&String::from_utf8_lossy(&chunk));
        }
    });
    read.await.expect("the stream ends when the job finishes");
    let names: Vec<&str> = body
        .lines()
        .filter_map(|l| l.strip_prefix("event: "))
        .collect();
    assert_eq!(names.first(), Some(&"status"));
    assert_eq!(
        names.iter().filter(|n| **n == "episode").count(),
        2,
        "{body}"
    );
    assert_eq!(
        names.iter().filter(|n| **n == "checkpoint").count(),
        2,
        "{body}"
    );
    assert!(body.contains("\"status\":\"running\""));
    assert!(
        body.trim_end().ends_with("\"status\":\"succeeded\"}"),
        "{body}"
    );
    let _ = blocker;
    app.stop().await;
}

#[tokio::test]
async fn sse_streams_end_on_shutdown() {
    let app = spawn_app_with(Options {
        runner: ScriptedRunner::new(Duration::from_millis(100)),
        ..Options::default()
    })
    .await;
    let id = app.submit(&train(1000, 0)).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let mut response = app.get(&format!("/v1/jobs/{id}/events")).await;
    let reader = tokio::spawn(async move { while let Ok(Some(_)) = response.chunk().await {} });
    app.wait_for_episodes(&id, 1, WAIT).await;
    let dir_holder = app.stop().await;
    tokio::time::timeout(Duration::from_secs(5), reader)
        .await
        .expect("the stream closed")
        .unwrap();
    drop(dir_holder);
}

#[tokio::test]
async fn pages_cover_every_job_once() {
    let app = spawn_app_with(Options {
        runner: ScriptedRunner::new(Duration::from_millis(1)),
        ..Options::default()
    })
    .await;
    let mut ids = Vec::new();
    for seed in 0..5 {
        ids.push(
            app.submit(&train(1, seed)).await["id"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    }
    let mut seen = Vec::new();
    let mut cursor: Option<String> = None;
    loop {
        let path = match &cursor {
            Some(c) => format!("/v1/jobs?limit=2&cursor={c}"),
            None => "/v1/jobs?limit=2".into(),
        };
        let page: Value = app.get(&path).await.json().await.unwrap();
        let jobs = page["jobs"].as_array().unwrap();
        assert!(jobs.len() <= 2);
        seen.extend(jobs.iter().map(|j| j["id"].as_str().unwrap().to_string()));
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    ids.reverse();
    assert_eq!(seen, ids, "newest first, each once");
    for id in &ids {
        app.wait_for(id, &["succeeded"], WAIT).await;
    }
    let filtered: Value = app
        .get("/v1/jobs?status=succeeded&kind=train")
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(filtered["jobs"].as_array().unwrap().len(), 5);
    let none: Value = app.get("/v1/jobs?kind=eval").await.json().await.unwrap();
    assert!(none["jobs"].as_array().unwrap().is_empty());
    app.stop().await;
}

#[tokio::test]
async fn exports_delete_and_metrics() {
    let app = spawn_app_with(Options {
        runner: ScriptedRunner::new(Duration::from_millis(1)),
        ..Options::default()
    })
    .await;
    let id = app.submit(&train(3, 0)).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    app.wait_for(&id, &["succeeded"], WAIT).await;

    let csv = app.get("/v1/jobs.csv").await.text().await.unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert!(header.contains(&"best_return") && header.contains(&"learning_rate"));
    let row: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(row.len(), header.len());
    let at = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
    assert_eq!(
        (at("id"), at("status"), at("best_return")),
        (id.as_str(), "succeeded", "1.0")
    );

    let eval =
        json!({"kind": "eval", "episodes": 2, "checkpoint": {"job_id": id, "which": "latest"}});
    let eval_id = app.submit(&eval).await["id"].as_str().unwrap().to_string();
    app.wait_for(&eval_id, &["succeeded"], WAIT).await;
    assert_eq!(app.rows().await[3], 1, "the eval job's summary is stored");

    let metrics = app.get("/metrics").await.text().await.unwrap();
    assert!(
        metrics.contains("kerb_jobs{status=\"succeeded\"} 2"),
        "{metrics}"
    );
    assert!(metrics.contains("kerb_episodes 5"), "{metrics}");
    assert!(
        metrics.contains("route=\"/v1/jobs/{id}\",status=\"200\""),
        "{metrics}"
    );
    assert!(metrics.contains("kerb_http_request_duration_seconds_bucket"));

    let dir = app.dir.path().join("jobs").join(&id);
    assert!(dir.exists());
    assert_eq!(app.delete(&format!("/v1/jobs/{id}")).await.status(), 204);
    assert!(!dir.exists(), "the job's files are gone");
    assert_error(app.get(&format!("/v1/jobs/{id}")).await, 404, "not_found").await;
    assert_eq!(
        app.rows().await,
        [1, 2, 0, 1],
        "only the eval job's rows remain"
    );
    app.stop().await;
}

#[tokio::test]
async fn readiness_and_health() {
    let app = spawn_app_with(Options::default()).await;
    assert_eq!(app.get("/healthz").await.status(), 200);
    let ready: Value = app.get("/readyz").await.json().await.unwrap();
    assert_eq!(ready["status"], "ready");
    app.stop().await;
}
