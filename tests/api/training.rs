//! End to end with kerb's real training and evaluation runners on tiny jobs.

use crate::helpers::{TestApp, assert_error, spawn_app, tiny_train};
use serde_json::{Value, json};
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(120);

/// A CSV cell matches its JSON value. Numbers compare as numbers: serde_json's default float
/// parser may land one ULP away from the shortest representation the server wrote.
fn assert_cell(cell: &str, value: &Value, name: &str) {
    match value {
        Value::Null => assert_eq!(cell, "", "column {name}"),
        Value::String(s) => assert_eq!(cell, s, "column {name}"),
        Value::Number(n) => {
            let (got, want) = (cell.parse::<f64>().unwrap(), n.as_f64().unwrap());
            assert!(
                (got - want).abs() <= want.abs() * 1e-15,
                "column {name}: {cell} vs {n}"
            );
        }
        other => assert_eq!(cell, other.to_string(), "column {name}"),
    }
}

/// The CLI's per-episode CSV at `path` holds the job's episode page row for row, in every
/// column but the wall time.
fn assert_rows_are_the_page(path: &std::path::Path, page: &Value) {
    let mut rows = csv::Reader::from_path(path).unwrap();
    let headers = rows.headers().unwrap().clone();
    let rows: Vec<csv::StringRecord> = rows.records().map(Result::unwrap).collect();
    let episodes = page["episodes"].as_array().unwrap();
    assert_eq!(rows.len(), episodes.len());
    for (row, episode) in rows.iter().zip(episodes) {
        for (name, cell) in headers.iter().zip(row) {
            if name != "wall_time_s" {
                assert_cell(cell, &episode[name], name);
            }
        }
    }
}

#[tokio::test]
async fn train_then_evaluate_its_checkpoint() {
    let app = spawn_app().await;
    let job = app.submit(&tiny_train()).await;
    let id = job["id"].as_str().unwrap().to_string();
    assert_eq!(
        job["hyperparameters"]["batch_size"], 4,
        "resolved hyperparameters are shown"
    );
    let done = app.wait_for(&id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(done["progress"]["episodes_done"], 3);
    assert!(done["progress"]["steps_per_second"].as_f64().unwrap() > 0.0);

    // JSON, CSV and the database agree.
    let json = app.get_json(&format!("/v1/jobs/{id}/episodes")).await;
    let episodes = json["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 3);
    let csv = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/episodes")))
        .header("accept", "text/csv")
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let same_csv = app
        .get(&format!("/v1/jobs/{id}/episodes?format=csv"))
        .await
        .text()
        .await
        .unwrap();
    assert_eq!(csv, same_csv);
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header[0], "episode");
    for (line, episode) in lines.zip(episodes) {
        let cells: Vec<&str> = line.split(',').collect();
        for (name, cell) in header.iter().zip(cells) {
            assert_cell(cell, &episode[*name], name);
        }
    }
    assert_eq!(app.stored_episodes(&id).await, [0, 1, 2]);
    let summary = app.get_json(&format!("/v1/jobs/{id}/summary")).await;
    assert_eq!(summary["count"], 3);
    let summary_csv = app
        .get(&format!("/v1/jobs/{id}/summary?format=csv"))
        .await
        .text()
        .await
        .unwrap();
    assert!(summary_csv.starts_with("count,max,min,mean,std,variance\n3,"));

    // Checkpoints list and download.
    let checkpoints = app.get_json(&format!("/v1/jobs/{id}/checkpoints")).await;
    let list = checkpoints["checkpoints"].as_array().unwrap();
    let latest = list
        .iter()
        .find(|c| c["kind"] == "latest")
        .expect("a latest checkpoint");
    let file = app.get(latest["download"].as_str().unwrap()).await;
    assert_eq!(file.status(), 200);
    let bytes = file.bytes().await.unwrap();
    assert_eq!(bytes.len() as i64, latest["size_bytes"].as_i64().unwrap());
    let png = app
        .get(&format!("/v1/jobs/{id}/curve.png"))
        .await
        .bytes()
        .await
        .unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let svg = app.get(&format!("/v1/jobs/{id}/curve.svg")).await;
    assert_eq!(svg.headers()["content-type"], "image/svg+xml");
    let svg = svg.text().await.unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("episode"), "{svg}");

    // Evaluate the latest checkpoint, recording a replay.
    let eval = json!({"kind": "eval", "episodes": 2, "seed": 5, "rules": "standard", "record": true,
                      "hyperparameters": {"max_episode_steps": 40},
                      "checkpoint": {"job_id": id, "which": "latest"}});
    let eval_id = app.submit(&eval).await["id"].as_str().unwrap().to_string();
    let done = app.wait_for(&eval_id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(app.stored_episodes(&eval_id).await, [0, 1]);
    let gif = app.get(&format!("/v1/jobs/{eval_id}/replay.gif")).await;
    assert_eq!(gif.status(), 200);
    assert_eq!(&gif.bytes().await.unwrap()[..3], b"GIF");
    // The training job exists but records no replay: a state, not a missing resource.
    let none = app.get(&format!("/v1/jobs/{id}/replay.gif")).await;
    assert_error(none, 409, "invalid_state").await;
    app.stop().await;
}

#[tokio::test]
async fn cancel_and_resume_a_real_run() {
    let app = spawn_app().await;
    let mut body = tiny_train();
    body["hyperparameters"]["episodes"] = json!(40);
    let id = app.submit(&body).await["id"].as_str().unwrap().to_string();
    app.wait_for_episodes(&id, 1, WAIT).await;
    app.post(&format!("/v1/jobs/{id}/cancel")).await;
    let cancelled = app.wait_for(&id, &["cancelled", "failed"], WAIT).await;
    assert_eq!(cancelled["status"], "cancelled", "{cancelled}");
    let done_before = cancelled["progress"]["episodes_done"].as_i64().unwrap();
    app.post(&format!("/v1/jobs/{id}/resume")).await;
    let done = app.wait_for(&id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert!(done_before < 40);
    assert_eq!(
        app.stored_episodes(&id).await,
        (0..40).collect::<Vec<i64>>()
    );
    app.stop().await;
}

/// A `kerb`-preset training job is the `kerb train` run of the same settings: the same episodes
/// and the same final checkpoint, though the job runs its two update shards and its
/// evaluation episodes on the server's threads (every core) and the CLI here on one.
#[tokio::test]
async fn a_training_job_is_the_cli_run() {
    let overrides = json!({
        "episodes": 4, "max_episode_steps": 80, "batch_size": 8, "buffer_size": 512,
        "learning_starts": 16, "eval_interval": 2, "eval_episodes": 2
    });
    let app = spawn_app().await;
    let body = json!({"kind": "train", "preset": "kerb", "seed": 7, "hyperparameters": overrides});
    let id = app.submit(&body).await["id"].as_str().unwrap().to_string();
    let done = app.wait_for(&id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(done["hyperparameters"]["update_shards"], 2);
    let page = app.get_json(&format!("/v1/jobs/{id}/episodes")).await;
    let job_checkpoint = app
        .dir
        .path()
        .join(format!("jobs/{id}/checkpoints/latest.safetensors"));

    let cli = tempfile::tempdir().unwrap();
    let out = cli.path().join("run");
    cli_train_kerb(&out, 7, &overrides);

    assert_rows_are_the_page(&out.join("episodes.csv"), &page);
    assert_eq!(
        kerb_agent::checkpoint::contents(&job_checkpoint).unwrap(),
        kerb_agent::checkpoint::contents(&out.join("checkpoints/latest.safetensors")).unwrap(),
        "the job's final checkpoint is the CLI run's"
    );
    app.stop().await;
}

/// An eval job with an `ensemble` is `kerb eval --ensemble` on the same checkpoint files, and
/// not the lone checkpoint's evaluation.
#[tokio::test]
async fn an_ensemble_eval_job_is_the_cli_ensemble() {
    let app = spawn_app().await;
    let id = app.submit(&tiny_train()).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let done = app.wait_for(&id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let reference = |episode: u64| json!({"job_id": id, "which": episode});
    let eval = json!({"kind": "eval", "episodes": 2, "seed": 5, "rules": "seed-test",
                      "checkpoint": reference(3), "ensemble": [reference(1), reference(2)]});
    let eval_id = app.submit(&eval).await["id"].as_str().unwrap().to_string();
    let done = app.wait_for(&eval_id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(
        done["evaluation"]["ensemble"],
        json!([reference(1), reference(2)])
    );
    let page = app.get_json(&format!("/v1/jobs/{eval_id}/episodes")).await;

    let checkpoints = app.dir.path().join(format!("jobs/{id}/checkpoints"));
    let checkpoint = |episode: u64| checkpoints.join(format!("episode_{episode}.safetensors"));
    let cli = tempfile::tempdir().unwrap();
    let evaluate = |name: &str, ensemble: &[u64]| {
        let out = cli.path().join(name);
        let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_kerb"));
        command.args([
            "eval",
            "--episodes",
            "2",
            "--seed",
            "5",
            "--rules",
            "seed-test",
        ]);
        command
            .arg("--checkpoint")
            .arg(checkpoint(3))
            .arg("--out")
            .arg(&out);
        for &member in ensemble {
            command.arg("--ensemble").arg(checkpoint(member));
        }
        assert!(command.output().unwrap().status.success());
        out
    };
    assert_rows_are_the_page(&evaluate("ensemble.csv", &[1, 2]), &page);
    let mut lone = csv::Reader::from_path(evaluate("lone.csv", &[])).unwrap();
    let lone: Vec<f64> = lone
        .deserialize::<std::collections::HashMap<String, String>>()
        .map(|row| row.unwrap()["q_values"].parse().unwrap())
        .collect();
    let ensemble: Vec<f64> = page["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["q_values"].as_f64().unwrap())
        .collect();
    assert!(
        lone.iter()
            .zip(&ensemble)
            .all(|(a, b)| (a - b).abs() > 1e-9 * a.abs().max(1.0)),
        "the members move every episode's mean Q-value: {lone:?} vs {ensemble:?}"
    );
    app.stop().await;
}

/// `kerb train` of the CLI: the kerb preset with `overrides`, seed `seed`, into `out`.
fn cli_train_kerb(out: &std::path::Path, seed: u64, overrides: &Value) {
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_kerb"));
    command.args(["train", "--preset", "kerb", "--threads", "1", "--quiet"]);
    command
        .args(["--seed", &seed.to_string()])
        .arg("--out")
        .arg(out);
    for (key, value) in overrides.as_object().unwrap() {
        command.args(["--set", &format!("{key}={value}")]);
    }
    assert!(command.status().unwrap().success());
}

/// The policy `kerb train` records for the kerb preset's seed 3 with `overrides`, trained into
/// `out`.
fn cli_policy(out: &std::path::Path, overrides: &Value) -> Value {
    cli_train_kerb(out, 3, overrides);
    serde_json::from_slice(&std::fs::read(out.join("policy.json")).unwrap()).unwrap()
}

/// An eval job of training job `id`'s policy on 2 held-out tracks, run to success: its id and
/// its final state.
async fn play_policy_on_heldout(app: &TestApp, id: &str) -> (String, Value) {
    let eval =
        json!({"kind": "eval", "policy": {"job_id": id}, "tracks": "heldout", "episodes": 2});
    let eval_id = app.submit(&eval).await["id"].as_str().unwrap().to_string();
    let played = app.wait_for(&eval_id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(played["status"], "succeeded", "{played}");
    (eval_id, played)
}

/// `kerb eval --policy` of run `out` on the same 2 held-out tracks, its episodes to `csv`.
fn cli_eval_policy_on_heldout(out: &std::path::Path, csv: &std::path::Path) -> Value {
    cli_eval(&[
        "--policy",
        out.to_str().unwrap(),
        "--tracks",
        "heldout",
        "--episodes",
        "2",
        "--out",
        csv.to_str().unwrap(),
    ])
}

/// `kerb eval` of the CLI with `args`, its JSON summary line.
fn cli_eval(args: &[&str]) -> Value {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_kerb"))
        .arg("eval")
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[tokio::test]
async fn a_distilling_job_has_the_cli_runs_student_and_an_eval_job_plays_it_alone() {
    let overrides = json!({
        "episodes": 4, "max_episode_steps": 80, "batch_size": 8, "buffer_size": 512,
        "learning_starts": 16, "eval_interval": 1, "eval_episodes": 2,
        "policy": "distil-2", "distil_updates": 30
    });
    let app = spawn_app().await;
    let body = json!({"kind": "train", "preset": "kerb", "seed": 3, "hyperparameters": overrides});
    let id = app.submit(&body).await["id"].as_str().unwrap().to_string();
    let done = app.wait_for(&id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let policy = &done["policy"];
    assert_eq!(policy["rule"], "distil-2", "{done}");
    assert_eq!(policy["members"][0]["checkpoint"], "distil-2-30");
    assert_eq!(policy["teachers"].as_array().unwrap().len(), 2);
    let checkpoints = app.get_json(&format!("/v1/jobs/{id}/checkpoints")).await;
    let kinds: Vec<&str> = checkpoints["checkpoints"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|c| c["kind"].as_str())
        .collect();
    assert_eq!(
        kinds.iter().filter(|k| **k == "distilled").count(),
        1,
        "{checkpoints}"
    );

    let cli = tempfile::tempdir().unwrap();
    let out = cli.path().join("run");
    let recorded = cli_policy(&out, &overrides);
    assert_eq!(&recorded, policy, "the job taught what the CLI run taught");

    let (eval_id, played) = play_policy_on_heldout(&app, &id).await;
    assert_eq!(played["evaluation"]["checkpoint"]["which"], "distilled");
    let ensemble = played["evaluation"]["ensemble"].as_array();
    assert!(ensemble.is_none_or(Vec::is_empty), "one network: {played}");
    let page = app.get_json(&format!("/v1/jobs/{eval_id}/episodes")).await;
    let csv = cli.path().join("policy.csv");
    cli_eval_policy_on_heldout(&out, &csv);
    assert_rows_are_the_page(&csv, &page);
    app.stop().await;
}

#[tokio::test]
async fn a_training_job_has_the_cli_runs_policy_and_an_eval_job_plays_it() {
    let overrides = json!({
        "episodes": 4, "max_episode_steps": 80, "batch_size": 8, "buffer_size": 512,
        "learning_starts": 16, "eval_interval": 1, "eval_episodes": 2
    });
    let app = spawn_app().await;
    let body = json!({"kind": "train", "preset": "kerb", "seed": 3, "hyperparameters": overrides});
    let id = app.submit(&body).await["id"].as_str().unwrap().to_string();
    let queued = app.job(&id).await;
    assert_eq!(
        queued["policy"],
        Value::Null,
        "no policy before the run ends"
    );
    let done = app.wait_for(&id, &["succeeded", "failed"], WAIT).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let policy = &done["policy"];
    assert_eq!(policy["rule"], "top-3", "{done}");
    assert_eq!(policy["members"].as_array().unwrap().len(), 3);

    let cli = tempfile::tempdir().unwrap();
    let out = cli.path().join("run");
    let recorded = cli_policy(&out, &overrides);
    assert_eq!(&recorded, policy, "the job chose what the CLI run recorded");

    let (eval_id, played) = play_policy_on_heldout(&app, &id).await;
    let settings = &played["evaluation"];
    assert_eq!(settings["seed"], 2_000_300);
    let members = policy["members"].as_array().unwrap();
    assert_eq!(settings["checkpoint"]["which"], members[0]["episode"]);
    assert_eq!(settings["ensemble"].as_array().unwrap().len(), 2);
    let page = app.get_json(&format!("/v1/jobs/{eval_id}/episodes")).await;
    let csv = cli.path().join("policy.csv");
    let by_cli = cli_eval_policy_on_heldout(&out, &csv);
    assert_eq!(by_cli["ensemble"].as_array().unwrap().len(), 2);
    assert_rows_are_the_page(&csv, &page);

    let refused = app
        .post_job(&json!({"kind": "eval", "policy": {"job_id": eval_id}}))
        .await;
    let error = assert_error(refused, 409, "policy_unavailable").await;
    assert_eq!(error["error"]["field"], "policy.job_id");
    let missing = app
        .post_job(&json!({"kind": "eval", "policy": {"job_id": "nope"}}))
        .await;
    assert_error(missing, 404, "not_found").await;
    let both = json!({"kind": "eval", "policy": {"job_id": id},
                      "checkpoint": {"job_id": id, "which": "best"}});
    let error = assert_error(app.post_job(&both).await, 422, "invalid_field").await;
    assert_eq!(error["error"]["field"], "policy");
    let seeded = json!({"kind": "eval", "policy": {"job_id": id}, "tracks": "test", "seed": 4});
    let error = assert_error(app.post_job(&seeded).await, 422, "invalid_field").await;
    assert_eq!(error["error"]["field"], "tracks");
    app.stop().await;
}
