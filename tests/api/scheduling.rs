//! The scheduler's mechanics with the real runner on short real jobs: concurrency limit,
//! priority order, cancel and resume, graceful restart, SSE, pagination and exports. Runs at
//! once and start order are seen, not inferred: a gated runner holds each real run at its
//! start until the test lets it go, so the test knows which jobs hold the slots.

use crate::helpers::{Options, TestApp, assert_error, short_train, spawn_app, spawn_app_with};
use kerb_service::testing::{Gate, GatedRunner, Hold};
use serde_json::{Value, json};
use std::sync::Arc;
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(60);

/// Long enough that a test acts on the job while it runs, then cancels it.
const LONG: u64 = 100_000;

async fn submit_train(app: &TestApp, episodes: u64, seed: u64) -> String {
    app.submit(&short_train(episodes, seed)).await["id"]
        .as_str()
        .unwrap()
        .to_string()
}

/// The ids of the jobs whose status is `status`, sorted.
async fn with_status(app: &TestApp, ids: &[String], status: &str) -> Vec<String> {
    let mut found = Vec::new();
    for id in ids {
        if app.job(id).await["status"] == status {
            found.push(id.clone());
        }
    }
    found.sort();
    found
}

/// The first of `ids` to succeed (the gate lets any one held run go).
async fn first_to_succeed(app: &TestApp, ids: &[String]) -> String {
    let deadline = tokio::time::Instant::now() + WAIT;
    loop {
        if let Some(id) = with_status(app, ids, "succeeded").await.into_iter().next() {
            return id;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "none of {ids:?} succeeded"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn sorted(mut ids: Vec<String>) -> Vec<String> {
    ids.sort();
    ids
}

/// A server whose runs each wait at their start until the test lets them go.
async fn gated_app(workers: usize) -> (TestApp, Gate) {
    let (runner, gate) = GatedRunner::new(Hold::AtStart);
    let app = spawn_app_with(Options {
        workers,
        runner,
        ..Options::default()
    })
    .await;
    (app, gate)
}

#[tokio::test]
async fn the_concurrency_limit_holds() {
    let (app, mut gate) = gated_app(2).await;
    let mut ids = Vec::new();
    for seed in 0..5 {
        ids.push(submit_train(&app, 3, seed).await);
    }
    // Two runs held at their start fill both slots: the other three stay queued.
    let mut held = vec![gate.reached().await, gate.reached().await];
    assert_eq!(
        with_status(&app, &ids, "running").await,
        sorted(held.clone())
    );
    assert_eq!(with_status(&app, &ids, "queued").await.len(), 3);
    // Each further run starts only once a slot is free: when it reaches the gate, the run
    // let go before it has finished and exactly two are running.
    let mut finished = 0;
    while finished < ids.len() {
        gate.open();
        let released = first_to_succeed(&app, &held).await;
        held.retain(|id| *id != released);
        finished += 1;
        if finished + held.len() < ids.len() {
            let next = gate.reached().await;
            held.push(next);
            assert_eq!(
                with_status(&app, &ids, "running").await,
                sorted(held.clone())
            );
        }
    }
    for id in &ids {
        let job = app.job(id).await;
        assert_eq!(job["progress"]["episodes_done"], 3, "{job}");
        assert_eq!(job["attempts"], 1, "{job}");
    }
    app.stop().await;
}

#[tokio::test]
async fn a_freed_slot_is_filled_at_once_not_at_the_next_tick() {
    // A tick far longer than the test: only the notifications can start the jobs.
    let app = spawn_app_with(Options {
        tick_ms: 600_000,
        ..Options::default()
    })
    .await;
    let started = std::time::Instant::now();
    let mut ids = Vec::new();
    for seed in 0..50 {
        ids.push(submit_train(&app, 1, seed).await);
    }
    for id in &ids {
        let job = app.wait_for(id, &["succeeded", "failed"], WAIT).await;
        assert_eq!(job["status"], "succeeded", "{job}");
    }
    let elapsed = started.elapsed();
    println!("50 one-episode jobs in {elapsed:?}");
    assert!(elapsed < Duration::from_secs(45), "{elapsed:?}");
    app.stop().await;
}

#[tokio::test]
async fn higher_priority_runs_first_then_fifo() {
    let (app, mut gate) = gated_app(1).await;
    let first = submit_train(&app, 1, 100).await;
    assert_eq!(gate.reached().await, first);
    let mut ids = Vec::new();
    for (seed, priority) in [(1, 0), (2, 0), (3, 5)] {
        let mut body = short_train(1, seed);
        body["priority"] = json!(priority);
        ids.push(app.submit(&body).await["id"].as_str().unwrap().to_string());
    }
    // The order runs reach the gate is the order they were claimed in.
    let mut claimed = Vec::new();
    for _ in &ids {
        gate.open();
        claimed.push(gate.reached().await);
    }
    gate.open();
    assert_eq!(claimed, [ids[2].clone(), ids[0].clone(), ids[1].clone()]);
    for id in &ids {
        app.wait_for(id, &["succeeded"], WAIT).await;
    }
    app.stop().await;
}

#[tokio::test]
async fn cancel_then_resume_continues_from_the_checkpoint() {
    let app = spawn_app().await;
    let total = 12;
    let id = submit_train(&app, total, 0).await;
    app.wait_for_episodes(&id, 2, WAIT).await;
    let cancelled = app.cancel(&id).await;
    let done = cancelled["progress"]["episodes_done"].as_i64().unwrap();
    assert!((2..total as i64).contains(&done), "stopped early: {done}");
    assert_eq!(
        app.stored_episodes(&id).await,
        (0..done).collect::<Vec<_>>()
    );
    assert_eq!(
        app.post(&format!("/v1/jobs/{id}/resume")).await.status(),
        200
    );
    let finished = app.wait_for(&id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(finished["status"], "succeeded", "{finished}");
    assert_eq!(finished["attempts"], 2);
    assert_eq!(
        app.stored_episodes(&id).await,
        (0..total as i64).collect::<Vec<i64>>()
    );
    app.stop().await;
}

#[tokio::test]
async fn a_graceful_restart_requeues_and_resumes_without_duplicates() {
    let app = spawn_app().await;
    let total = 12;
    let id = submit_train(&app, total, 0).await;
    app.wait_for_episodes(&id, 2, WAIT).await;
    let dir = app.stop().await;

    let again = spawn_app_with(Options {
        data_dir: Some(Arc::clone(&dir)),
        ..Options::default()
    })
    .await;
    let stopped_at = again.stored_episodes(&id).await.len() as i64;
    assert!(
        (2..total as i64).contains(&stopped_at),
        "stopped early: {stopped_at}"
    );
    let job = again.wait_for(&id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 2, "claimed again after the restart");
    assert_eq!(
        again.stored_episodes(&id).await,
        (0..total as i64).collect::<Vec<i64>>()
    );
    again.stop().await;
}

#[tokio::test]
async fn events_stream_until_the_job_finishes() {
    let app = spawn_app().await;
    // The blocker keeps the job queued until the stream is open, so it sees every event.
    let blocker = submit_train(&app, LONG, 9).await;
    app.wait_for(&blocker, &["running"], WAIT).await;
    let id = submit_train(&app, 2, 0).await;
    let response = app.get(&format!("/v1/jobs/{id}/events")).await;
    assert_eq!(response.status(), 200);
    assert!(
        response.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/event-stream")
    );
    app.cancel(&blocker).await;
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
    // One `latest` checkpoint per episode: the preset's periodic interval is 100.
    assert_eq!(
        names.iter().filter(|n| **n == "checkpoint").count(),
        2,
        "{body}"
    );
    // Checkpoint events say where to download the file, never where the server keeps it.
    let data_dir = app.dir.path().to_string_lossy().to_string();
    assert!(
        !body.contains(&data_dir),
        "a server path in the stream: {body}"
    );
    assert!(!body.contains("\"path\""), "{body}");
    // The `latest` slot is rewritten every episode, so the newest one is there to download.
    let newest = body
        .lines()
        .filter_map(|l| l.strip_prefix("data: "))
        .map(|line| serde_json::from_str::<Value>(line).unwrap())
        .rfind(|event| event["type"] == "checkpoint")
        .expect("a checkpoint event");
    let download = newest["record"]["download"].as_str().unwrap();
    assert_eq!(app.get(download).await.status(), 200, "{download}");
    assert!(body.contains("\"status\":\"queued\""), "{body}");
    assert!(body.contains("\"status\":\"running\""), "{body}");
    assert!(
        body.trim_end().ends_with("\"status\":\"succeeded\"}"),
        "{body}"
    );
    app.stop().await;
}

/// One SSE event: its id, name and JSON data.
#[derive(Debug, PartialEq)]
struct Sent {
    id: String,
    name: String,
    data: Value,
}

/// Reads a whole (finite) event stream, resuming after `last_event_id` when given.
async fn read_events(app: &TestApp, path: &str, last_event_id: Option<&str>) -> Vec<Sent> {
    let mut request = app.client.get(app.url(path));
    if let Some(id) = last_event_id {
        request = request.header("Last-Event-ID", id);
    }
    let response = request.send().await.unwrap();
    assert_eq!(response.status(), 200);
    let body = tokio::time::timeout(WAIT, response.text())
        .await
        .expect("the stream of a finished job ends")
        .unwrap();
    body.split("\n\n")
        .filter(|block| block.contains("data: "))
        .map(|block| {
            let field = |name: &str| {
                block
                    .lines()
                    .find_map(|l| l.strip_prefix(name))
                    .unwrap_or_else(|| panic!("no {name} in {block}"))
                    .to_string()
            };
            Sent {
                id: field("id: "),
                name: field("event: "),
                data: serde_json::from_str(&field("data: ")).unwrap(),
            }
        })
        .collect()
}

#[tokio::test]
async fn late_subscribers_get_the_history_and_streams_resume_after_their_last_id() {
    let app = spawn_app().await;
    let id = submit_train(&app, 6, 3).await;
    app.wait_for(&id, &["succeeded"], WAIT).await;
    let path = format!("/v1/jobs/{id}/events");
    let all = read_events(&app, &path, None).await;
    let episodes = |events: &[Sent]| -> Vec<u64> {
        events
            .iter()
            .filter(|e| e.name == "episode")
            .map(|e| e.data["record"]["episode"].as_u64().unwrap())
            .collect()
    };
    assert_eq!(
        episodes(&all),
        [0, 1, 2, 3, 4, 5],
        "the stored history first"
    );
    let last = all.last().unwrap();
    assert_eq!(
        (last.name.as_str(), &last.data["status"]),
        ("status", &json!("succeeded"))
    );
    assert!(all.iter().any(|e| e.name == "checkpoint"), "{all:?}");

    // Reconnecting after episode 2's event gives exactly what came after it.
    let cut = all
        .iter()
        .position(|e| e.name == "episode" && e.data["record"]["episode"] == 2);
    let (seen, unseen) = all.split_at(cut.unwrap() + 1);
    let resumed = read_events(&app, &path, Some(&seen.last().unwrap().id)).await;
    assert_eq!(resumed, unseen, "nothing lost, nothing twice");
    assert_eq!(episodes(&resumed), [3, 4, 5]);
    let since = read_events(
        &app,
        &format!("{path}?since={}", seen.last().unwrap().id),
        None,
    )
    .await;
    assert_eq!(since, unseen, "?since= resumes the same way");

    // An id this server never issued (another server's, a stale client's) is only a hint
    // that cannot be followed: the stream starts at the beginning, losing nothing. An explicit
    // `?since=` that is not an id is refused.
    let unknown = read_events(&app, &path, Some("yesterday")).await;
    assert_eq!(
        unknown, all,
        "an unknown Last-Event-ID replays from the start"
    );
    let bad = app.get(&format!("{path}?since=yesterday")).await;
    let error = assert_error(bad, 400, "invalid_query").await;
    assert_eq!(error["error"]["field"], "since");
    app.stop().await;
}

#[tokio::test]
async fn sse_streams_end_on_shutdown() {
    let app = spawn_app().await;
    let id = submit_train(&app, LONG, 0).await;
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
    let app = spawn_app().await;
    let mut ids = Vec::new();
    for seed in 0..5 {
        ids.push(submit_train(&app, 1, seed).await);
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
    let filtered = app.get_json("/v1/jobs?status=succeeded&kind=train").await;
    assert_eq!(filtered["jobs"].as_array().unwrap().len(), 5);
    let none: Value = app.get("/v1/jobs?kind=eval").await.json().await.unwrap();
    assert!(none["jobs"].as_array().unwrap().is_empty());
    app.stop().await;
}

#[tokio::test]
async fn exports_delete_and_metrics() {
    let app = spawn_app().await;
    let id = submit_train(&app, 3, 0).await;
    app.wait_for(&id, &["succeeded"], WAIT).await;
    let episodes = app.get_json(&format!("/v1/jobs/{id}/episodes")).await;
    let best = episodes["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["episodic_return"].as_f64().unwrap())
        .fold(f64::NEG_INFINITY, f64::max);

    let csv = app.get("/v1/jobs.csv").await.text().await.unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert!(header.contains(&"best_return") && header.contains(&"learning_rate"));
    let row: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(row.len(), header.len());
    let at = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
    assert_eq!((at("id"), at("status")), (id.as_str(), "succeeded"));
    assert_eq!(at("best_return").parse::<f64>().unwrap(), best);
    assert_eq!(at("max_episode_steps"), "30", "hyperparameter columns");

    // The checkpoint trained at 3 frames per decision; the job asks for every frame.
    let eval = json!({"kind": "eval", "episodes": 2,
                      "hyperparameters": {"max_episode_steps": 30, "action_repeat": 1},
                      "checkpoint": {"job_id": id, "which": "latest"}});
    let eval_id = app.submit(&eval).await["id"].as_str().unwrap().to_string();
    app.wait_for(&eval_id, &["succeeded"], WAIT).await;
    assert_eq!(app.rows().await[3], 1, "the eval job's summary is stored");
    let played = app.get_json(&format!("/v1/jobs/{eval_id}/episodes")).await;
    for e in played["episodes"].as_array().unwrap() {
        assert_eq!(e["decisions"], e["steps"], "one decision per frame: {e}");
    }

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

    // Its working directory and its directory in the (local) artifact store.
    let dirs = ["jobs", "artifacts/jobs"].map(|d| app.dir.path().join(d).join(&id));
    assert!(dirs.iter().all(|dir| dir.exists()));
    assert_eq!(app.delete(&format!("/v1/jobs/{id}")).await.status(), 204);
    for dir in dirs {
        assert!(!dir.exists(), "the job's files are gone: {}", dir.display());
    }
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
    let app = spawn_app().await;
    assert_eq!(app.get("/healthz").await.status(), 200);
    let ready: Value = app.get("/readyz").await.json().await.unwrap();
    assert_eq!(ready["status"], "ready");
    app.stop().await;
}
