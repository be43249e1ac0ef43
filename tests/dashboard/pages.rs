//! Each page used as a person would: submit from the form and watch the curve grow, cancel,
//! resume and delete with the buttons, see the API's error next to the field, compare two
//! jobs, give the token when asked, and load a thousand jobs.

use crate::browser::Browser;
use crate::helpers::{Options, TestApp, short_train, spawn_app, spawn_app_with};
use serde_json::{Value, json};
use std::time::{Duration, Instant};

const MINUTE: Duration = Duration::from_secs(60);

/// A short real training job that checkpoints and evaluates along the way.
fn small_train(seed: u64, episodes: u64, gamma: f64) -> Value {
    json!({
        "kind": "train", "preset": "seed", "seed": seed, "episodes": episodes,
        "hyperparameters": {
            "max_episode_steps": 60, "batch_size": 4, "buffer_size": 512, "learning_starts": 8,
            "checkpoint_interval": 4, "eval_interval": 4, "eval_episodes": 2, "gamma": gamma
        }
    })
}

/// The page's view element, read as `view.<what>`.
fn view(what: &str) -> String {
    format!("document.getElementById('view').{what}")
}

/// Types an override row's key and value into the form's last row.
async fn add_override(browser: &Browser, key: &str, value: &str) {
    browser.click("#add-override").await;
    browser
        .type_into("#overrides [data-override]:last-child .key", key)
        .await;
    browser
        .type_into("#overrides [data-override]:last-child .value", value)
        .await;
}

/// The text of the error shown under the form's field `name`, as a page expression.
fn field_error(name: &str) -> String {
    format!("document.querySelector('.field[data-field=\"{name}\"] .field-error').textContent")
}

fn id_of(job: &Value) -> String {
    job["id"].as_str().expect("an id").to_string()
}

#[tokio::test]
async fn a_training_job_submitted_from_the_form_learns_on_the_page() {
    let Some(browser) = Browser::start("dashboard::submit").await else {
        return;
    };
    let app = spawn_app().await;
    browser.open(&app.url("/#/submit")).await;
    browser.element("#f-preset").await;
    browser.type_into("#f-seed", "3").await;
    browser.type_into("#f-episodes", "40").await;
    for (key, value) in [
        ("max_episode_steps", "150"),
        ("batch_size", "4"),
        ("buffer_size", "1024"),
        ("learning_starts", "8"),
        ("eval_interval", "10"),
        ("eval_episodes", "2"),
        ("checkpoint_interval", "10"),
    ] {
        add_override(&browser, key, value).await;
    }
    browser.click("#submit-button").await;
    let hash = browser
        .wait(
            "location.hash.startsWith('#/job/') && location.hash",
            "the job page",
        )
        .await;
    let id = hash
        .as_str()
        .unwrap()
        .trim_start_matches("#/job/")
        .to_string();
    let job = app.job(&id).await;
    assert_eq!(job["request"]["seed"], 3);
    assert_eq!(job["hyperparameters"]["max_episode_steps"], 150);
    assert_eq!(job["progress"]["episodes_total"], 40);

    // The curve grows while the job runs: several different lengths seen before the end.
    let curve = "Number(document.getElementById('curve')?.dataset.episodes ?? 0)";
    let mut seen = Vec::new();
    let started = Instant::now();
    loop {
        let drawn = browser.js(curve).await.as_i64().unwrap_or(0);
        if seen.last() != Some(&drawn) {
            seen.push(drawn);
        }
        if drawn == 40 {
            break;
        }
        assert!(started.elapsed() < MINUTE, "the curve stopped at {seen:?}");
        tokio::time::sleep(Duration::from_millis(30)).await;
    }
    assert!(seen.len() >= 4, "the curve grew in steps {seen:?}");
    assert!(seen.windows(2).all(|w| w[0] < w[1]), "{seen:?}");

    browser
        .wait(
            &format!("{} === 'succeeded'", view("dataset.status")),
            "success",
        )
        .await;
    let evaluations = browser
        .js("document.querySelectorAll('#evaluations tbody tr').length")
        .await;
    assert_eq!(evaluations, json!(4), "an evaluation every 10 episodes");
    // The chart redraws at most every 250 ms, so the last evaluation may reach it a moment
    // after the table (which is written on each event).
    browser
        .wait(
            "document.getElementById('curve').dataset.evaluations === '4'",
            "the fourth evaluation on the chart",
        )
        .await;
    let downloads = browser
        .js("document.querySelectorAll('#side [data-download]').length")
        .await;
    let stored = app.get_json(&format!("/v1/jobs/{id}/checkpoints")).await;
    assert_eq!(
        downloads,
        json!(stored["checkpoints"].as_array().unwrap().len())
    );
    assert!(downloads.as_u64().unwrap() >= 2, "{stored}");
    // The human line is there on demand, and the y axis makes room for it.
    browser.click("#show-human").await;
    let shown = browser
        .js("document.querySelectorAll('.u-legend .u-series:not(.u-off)').length")
        .await;
    assert_eq!(
        shown,
        json!(5),
        "x, returns, average, evaluations and the human line"
    );
    browser.click("#show-human").await;
    browser.screenshot("job").await;
    browser.close().await;
}

#[tokio::test]
async fn the_buttons_cancel_resume_and_delete_a_running_job() {
    let Some(browser) = Browser::start("dashboard::cancel").await else {
        return;
    };
    let app = spawn_app().await;
    let id = id_of(&app.submit(&short_train(100_000, 1)).await);
    app.wait_for(&id, &["running"], MINUTE).await;
    browser.open(&app.url(&format!("/#/job/{id}"))).await;
    let status = view("dataset.status");
    browser
        .wait(&format!("{status} === 'running'"), "running")
        .await;
    browser.click("[data-action=cancel]").await;
    browser
        .wait(&format!("{status} === 'cancelled'"), "cancelled")
        .await;
    assert_eq!(app.job(&id).await["status"], "cancelled");

    browser.click("[data-action=resume]:not([disabled])").await;
    app.wait_for(&id, &["queued", "running"], MINUTE).await;
    browser
        .wait(&format!("{status} === 'running'"), "running again")
        .await;
    browser.click("[data-action=cancel]:not([disabled])").await;
    browser
        .wait(&format!("{status} === 'cancelled'"), "cancelled again")
        .await;

    browser.click("[data-action=delete]:not([disabled])").await;
    browser.accept().await;
    browser
        .wait("location.hash === '#/jobs'", "back to the jobs")
        .await;
    assert_eq!(app.get(&format!("/v1/jobs/{id}")).await.status(), 404);
    browser.close().await;
}

#[tokio::test]
async fn the_apis_error_is_shown_next_to_the_field_it_names() {
    let Some(browser) = Browser::start("dashboard::errors").await else {
        return;
    };
    let app = spawn_app().await;
    browser.open(&app.url("/#/submit")).await;
    browser.type_into("#f-seed", "-1").await;
    browser.click("#submit-button").await;
    let seed_error = field_error("seed");
    let message = browser.wait(&seed_error, "the seed's error").await;
    assert!(
        message
            .as_str()
            .unwrap()
            .contains("invalid value for `seed`"),
        "{message}"
    );
    assert!(
        message.as_str().unwrap().contains("invalid_field"),
        "{message}"
    );
    browser.screenshot("submit").await;

    // Fixed, the next error is the override's: shown on its row, and the seed's is gone.
    browser.type_into("#f-seed", "1").await;
    add_override(&browser, "gammma", "0.9").await;
    browser.click("#submit-button").await;
    let row_error = "document.querySelector('[data-override].invalid .field-error')?.textContent";
    let message = browser.wait(row_error, "the override's error").await;
    assert!(
        message.as_str().unwrap().contains("unknown_hyperparameter"),
        "{message}"
    );
    assert_eq!(browser.js(&seed_error).await, json!(""));
    let listed = app.get_json("/v1/jobs").await;
    assert_eq!(listed["jobs"], json!([]), "nothing was stored");
    browser.close().await;
}

/// An ensemble evaluation from the form: a member that names no job is refused next to the
/// ensemble field, then the job's own checkpoints as members are submitted and run.
#[tokio::test]
async fn an_ensemble_evaluation_is_submitted_from_the_form() {
    let Some(browser) = Browser::start("dashboard::ensemble").await else {
        return;
    };
    let app = spawn_app().await;
    let train = id_of(&app.submit(&small_train(1, 8, 0.99)).await);
    app.wait_for(&train, &["succeeded"], MINUTE).await;
    browser
        .open(&app.url(&format!("/#/submit?eval={train}")))
        .await;
    browser.element("#f-ensemble").await;
    browser.type_into("#f-episodes", "2").await;
    browser.type_into("#f-ensemble", "4, nope:best").await;
    browser.click("#submit-button").await;
    let message = browser
        .wait(&field_error("ensemble"), "the member's error")
        .await;
    assert!(
        message.as_str().unwrap().contains("(not_found)"),
        "{message}"
    );
    assert_eq!(app.get_json("/v1/jobs?kind=eval").await["jobs"], json!([]));

    browser
        .js("document.getElementById('f-ensemble').value = ''")
        .await;
    browser.type_into("#f-ensemble", "4, 8").await;
    browser.click("#submit-button").await;
    browser
        .wait(
            "location.hash.startsWith('#/job/') || null",
            "the new job's page",
        )
        .await;
    let jobs = app.get_json("/v1/jobs?kind=eval").await;
    let eval = id_of(&jobs["jobs"][0]);
    let done = app.wait_for(&eval, &["succeeded", "failed"], MINUTE).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let member = |which: u64| json!({"job_id": train, "which": which});
    assert_eq!(
        done["evaluation"]["ensemble"],
        json!([member(4), member(8)])
    );
    assert_eq!(done["evaluation"]["checkpoint"]["which"], "latest");
    browser.close().await;
}

/// Two finished training jobs, an evaluation of the first with its GIF, and one running.
async fn a_small_sweep(app: &TestApp) -> (String, String, String) {
    let first = id_of(&app.submit(&small_train(1, 12, 0.99)).await);
    let second = id_of(&app.submit(&small_train(2, 12, 0.95)).await);
    let eval = json!({
        "kind": "eval", "episodes": 2, "record": true, "rules": "standard",
        "hyperparameters": { "max_episode_steps": 60 },
        "checkpoint": { "job_id": first, "which": "latest" }
    });
    app.wait_for(&first, &["succeeded"], MINUTE).await;
    let eval = id_of(&app.submit(&eval).await);
    app.wait_for(&second, &["succeeded"], MINUTE).await;
    app.wait_for(&eval, &["succeeded"], MINUTE).await;
    app.submit(&short_train(100_000, 3)).await;
    (first, second, eval)
}

#[tokio::test]
async fn two_jobs_are_compared_from_the_jobs_page() {
    let Some(browser) = Browser::start("dashboard::compare").await else {
        return;
    };
    let app = spawn_app().await;
    let (first, second, eval) = a_small_sweep(&app).await;
    browser.open(&app.url("/")).await;
    browser
        .wait(&format!("{} === '4'", view("dataset.loaded")), "four jobs")
        .await;
    let running = "document.querySelector('tbody .badge.running')";
    browser.wait(running, "the running job's row").await;
    browser.screenshot("jobs").await;

    browser.click(&format!("[data-select='{first}']")).await;
    browser.click(&format!("[data-select='{second}']")).await;
    browser.click("#compare-selected").await;
    browser
        .wait(
            "document.getElementById('compare-chart')?.dataset.series",
            "the chart",
        )
        .await;
    assert_eq!(
        browser.js("location.hash").await,
        json!(format!("#/compare/{first},{second}"))
    );
    assert_eq!(
        browser
            .js("document.getElementById('compare-chart').dataset.series")
            .await,
        json!("2")
    );
    let differing = browser
        .js("[...document.querySelectorAll('table.compare tr.diff th')].map(th => th.textContent)")
        .await;
    assert_eq!(
        differing,
        json!(["gamma"]),
        "only gamma differs between the two"
    );
    browser.screenshot("compare").await;

    // The evaluation's page shows its replay, fetched with the page's credentials.
    browser.open(&app.url(&format!("/#/job/{eval}"))).await;
    browser
        .wait(
            "document.getElementById('replay')?.naturalWidth",
            "the replay GIF",
        )
        .await;
    browser.screenshot("eval").await;
    browser.close().await;
}

#[tokio::test]
async fn the_page_asks_for_the_token_and_streams_with_it() {
    let Some(browser) = Browser::start("dashboard::token").await else {
        return;
    };
    let app = spawn_app_with(Options {
        token: Some("s3cret".into()),
        ..Options::default()
    })
    .await;
    let id = id_of(&app.submit(&small_train(1, 8, 0.99)).await);
    app.wait_for(&id, &["succeeded"], MINUTE).await;
    browser.open(&app.url(&format!("/#/job/{id}"))).await;
    browser
        .wait(
            "document.getElementById('token-dialog').open",
            "the token dialog",
        )
        .await;
    browser.type_into("#token-dialog input", "wrong").await;
    browser.click("#token-dialog button").await;
    let refused = "document.getElementById('token-dialog').open && document.getElementById('token-error').textContent";
    let said = browser.wait(refused, "the refusal").await;
    assert!(said.as_str().unwrap().contains("refused"), "{said}");
    browser.type_into("#token-dialog input", "s3cret").await;
    browser.click("#token-dialog button").await;
    // The stream needs the token too: the curve fills with every stored episode.
    browser
        .wait(
            "document.getElementById('curve')?.dataset.episodes === '8'",
            "the curve",
        )
        .await;
    assert_eq!(
        browser.js("sessionStorage.getItem('kerb.token')").await,
        json!("s3cret")
    );
    browser.close().await;
}

#[tokio::test]
async fn a_thousand_jobs_load_and_keep_updating() {
    let Some(browser) = Browser::start("dashboard::thousand").await else {
        return;
    };
    let app = spawn_app().await;
    let running = id_of(&app.submit(&short_train(100_000, 1)).await);
    for seed in 2..=1000 {
        app.submit(&short_train(10, seed)).await;
    }
    app.wait_for(&running, &["running"], MINUTE).await;
    browser.open(&app.url("/")).await;
    browser
        .wait(
            &format!("{} === '1000'", view("dataset.loaded")),
            "a thousand jobs",
        )
        .await;
    let load_ms = browser.js(&view("dataset.loadMs")).await;
    assert_eq!(
        browser
            .js("document.querySelectorAll('tbody tr').length")
            .await,
        json!(1000)
    );

    // Updates: the running job's row changes, poll after poll, and no task of the page's
    // blocks it for long meanwhile. Chromium reports every task over 50 ms; the bound is
    // generous for a loaded CI machine, and a page that redrew all 1000 rows at each poll
    // would pass it only on a fast one.
    browser
        .js("(window.longTasks = [], new PerformanceObserver(l => window.longTasks.push(...l.getEntries().map(e => e.duration))).observe({type: 'longtask'}))")
        .await;
    let progress =
        format!("document.querySelector(\"tr[data-id='{running}'] .progress-text\").textContent");
    const UPDATES: usize = 3;
    for _ in 0..UPDATES {
        let before = browser.js(&progress).await;
        browser
            .wait(
                &format!("{progress} !== {before}"),
                "the running row to update",
            )
            .await;
    }
    let longest = browser
        .js("Math.max(0, ...window.longTasks)")
        .await
        .as_f64()
        .expect("a duration");
    eprintln!(
        "dashboard: 1000 jobs loaded and drawn in {load_ms} ms; longest task over {UPDATES} updates {longest} ms"
    );
    assert!(
        longest < LONGEST_TASK_MS,
        "a task of {longest} ms while the page updated (bound {LONGEST_TASK_MS} ms)"
    );
    browser.close().await;
}

/// The longest task the dashboard of a thousand jobs may run while it updates.
const LONGEST_TASK_MS: f64 = 750.0;

/// A finished training job's page shows its policy (rule and members, best first), and its
/// button submits an evaluation of that policy on the test tracks, then opens its page.
#[tokio::test]
async fn a_finished_runs_policy_is_shown_and_evaluated_from_its_page() {
    let Some(browser) = Browser::start("dashboard::policy").await else {
        return;
    };
    let app = spawn_app().await;
    let mut body = small_train(3, 8, 0.99);
    body["hyperparameters"]["policy"] = json!("top-2");
    let train = id_of(&app.submit(&body).await);
    let done = app.wait_for(&train, &["succeeded"], MINUTE).await;
    browser.open(&app.url(&format!("/#/job/{train}"))).await;
    browser.element("#policy").await;
    assert_eq!(
        browser
            .js("document.getElementById('policy-rule').textContent")
            .await,
        json!("top-2")
    );
    let shown = browser
        .js("[...document.querySelectorAll('#policy tbody td:first-child')].map((td) => td.textContent)")
        .await;
    let members = done["policy"]["members"].as_array().unwrap();
    let slots: Vec<&Value> = members.iter().map(|m| &m["checkpoint"]).collect();
    assert_eq!(shown, json!(slots));

    browser.click("[data-action='evaluate-policy']").await;
    let another_job = format!(
        "location.hash.startsWith('#/job/') && !location.hash.includes('{train}') ? location.hash : null"
    );
    let hash = browser.wait(&another_job, "the evaluation's page").await;
    let eval = hash
        .as_str()
        .unwrap()
        .trim_start_matches("#/job/")
        .to_string();
    let job = app.job(&eval).await;
    assert_eq!(job["evaluation"]["policy"], json!({"job_id": train}));
    assert_eq!(job["evaluation"]["tracks"], "test");
    assert_eq!(
        job["evaluation"]["checkpoint"]["which"],
        members[0]["episode"]
    );
    assert_eq!(
        job["evaluation"]["ensemble"][0]["which"],
        members[1]["episode"]
    );
    app.cancel(&eval).await;
    browser.close().await;
}

/// An experiment's page follows it to its end: each run's jobs linked, the arms' table, and
/// the verdict the API gives; the list page links to it; an extension's page links to it.
#[tokio::test]
async fn an_experiment_is_followed_to_its_verdict_on_its_page() {
    let Some(browser) = Browser::start("dashboard::experiment").await else {
        return;
    };
    let app = spawn_app_with(Options {
        workers: 2,
        ..Options::default()
    })
    .await;
    let spec_path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/smoke.toml");
    let spec: Value = toml::from_str(&std::fs::read_to_string(spec_path).unwrap()).unwrap();
    let response = app.post_json("/v1/experiments", &spec).await;
    assert_eq!(response.status(), 201);
    let id = id_of(&response.json().await.unwrap());
    browser.open(&app.url(&format!("/#/experiment/{id}"))).await;
    browser.element("#runs").await;
    browser
        .wait_for(
            &format!("{} === 'succeeded' || null", view("dataset.status")),
            "the experiment's end",
            Duration::from_secs(180),
        )
        .await;
    let shown = browser
        .js("document.getElementById('verdict').dataset.verdict")
        .await;
    let done = app.get_json(&format!("/v1/experiments/{id}")).await;
    let adopted = done["summary"]["verdict"]["adopted"].as_bool().unwrap();
    assert_eq!(
        shown,
        json!(if adopted { "adopted" } else { "not-adopted" })
    );
    let links = browser
        .js("document.querySelectorAll('#runs a[href^=\"#/job/\"]').length")
        .await;
    // 9 runs, each a training (own or shared) and two evaluations.
    assert_eq!(links, json!(27));
    let arms = browser
        .js("document.querySelectorAll('#arms tbody tr').length")
        .await;
    assert_eq!(arms, json!(6));

    browser.open(&app.url("/#/experiments")).await;
    let listed = browser
        .wait(
            "document.querySelector('#experiments a')?.getAttribute('href') || null",
            "the list's link",
        )
        .await;
    assert_eq!(listed, json!(format!("#/experiment/{id}")));

    // An extension's page links to the experiment it extends and lists every seed's runs.
    let more = json!({"name": "smoke-more", "extends": id, "seeds": [3]});
    let response = app.post_json("/v1/experiments", &more).await;
    assert_eq!(response.status(), 201);
    let more_id = id_of(&response.json().await.unwrap());
    browser
        .open(&app.url(&format!("/#/experiment/{more_id}")))
        .await;
    // The view's status is the last page's until the extension's first render.
    browser.element("#extends").await;
    browser
        .wait_for(
            &format!("{} === 'succeeded' || null", view("dataset.status")),
            "the extension's end",
            Duration::from_secs(180),
        )
        .await;
    let earlier = browser
        .js("document.querySelector('#extends a').getAttribute('href')")
        .await;
    assert_eq!(earlier, json!(format!("#/experiment/{id}")));
    let links = browser
        .js("document.querySelectorAll('#runs a[href^=\"#/job/\"]').length")
        .await;
    assert_eq!(links, json!(36), "12 runs: the 9 extended and 3 of its own");
    browser.close().await;
}
