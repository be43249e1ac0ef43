//! The fleet, for real: an API-only `kerb serve --workers 0` and three `kerb worker`
//! processes on one PostgreSQL database and one S3 store (moto's server), each process with a
//! data directory of its own as if on machines of their own, six training jobs, one worker
//! killed with SIGKILL mid-job and another frozen with SIGSTOP past its lease, then woken
//! with SIGCONT. Every job must succeed with every episode stored once; the jobs run twice
//! each (same seed and settings) must agree row for row, interrupted or not; the store's claim
//! history must show no job held by two workers at once; and no row may have been written
//! under a lease after that lease ended (each row records the epoch it was written under).
//!
//! Then a database outage: the PostgreSQL server goes away for 20 s under a running job (a
//! server of the test's own, never the machine's); the API answers 503 `not_ready`
//! meanwhile, the worker waits with its run's state in hand, and the job finishes with
//! every episode once.
//!
//! Then clocks: workers whose wall clocks are 10 minutes ahead and 10 minutes behind (Debian's
//! libfaketime) join a healthy worker's fleet. Leases are the database's, so they take no live
//! job over, nobody takes theirs, and once killed their leases end when the database says so.
//!
//! Needs PostgreSQL and moto (see `kerb_service::testing`), the clock test libfaketime too:
//! skipped, and said so, without.
//! Also: a process refuses to start on a store it cannot use (a wrong or unreachable database,
//! an unreachable S3 endpoint, a missing bucket, credentials the server refuses), with the cause.

// Shared with the other fleet tests, which use what this one does not.
#[allow(dead_code)]
#[path = "common/fleet_http.rs"]
mod fleet_http;

use fleet_http::{assert_each_episode_once, submit, tiny_training, wait_all_succeeded, wait_until};
use kerb_service::jobs::JobStatus;
use kerb_service::store::{Backend, ClaimRow, Store};
use kerb_service::testing::{
    FakeTime, S3Server, Scratch, TEST_BUCKET, ThrowawayPostgres, listening_address,
};
use serde_json::{Value, json};
use sqlx::Row;
use std::collections::HashMap;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const EPISODES: u64 = 60;

/// The lease of the fleet's processes, in seconds: short, so that lost leases end soon.
const FLEET_LEASE_SECS: u64 = 2;

/// A training job of a few seconds: the seed preset on episodes of up to 150 frames.
fn job(seed: u64) -> Value {
    tiny_training(seed, EPISODES, 150)
}

/// The same job with an episode budget of `episodes`.
fn job_lasting(episodes: u64) -> Value {
    tiny_training(0, episodes, 150)
}

/// A `kerb` process of the fleet.
struct Process {
    child: Child,
    address: String,
    /// Its own data directory, when it has one.
    data: Option<tempfile::TempDir>,
}

impl Process {
    /// A process of the fleet: its own data directory, the shared database and S3 store.
    fn start_in_fleet(role: &str, database_url: &str, s3: &S3Server, extra: &[&str]) -> Process {
        Self::start_in_fleet_with_env(role, database_url, s3, extra, Vec::new())
    }

    /// As [`Process::start_in_fleet`], with more environment (`env`).
    fn start_in_fleet_with_env(
        role: &str,
        database_url: &str,
        s3: &S3Server,
        extra: &[&str],
        mut env: Vec<(&str, String)>,
    ) -> Process {
        let data = tempfile::tempdir().unwrap();
        let mut args = vec!["--artifacts".to_string(), s3.url("fleet")];
        args.extend(extra.iter().map(|a| a.to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        env.extend(s3.env());
        let mut process = Self::start_with_lease(
            role,
            database_url,
            data.path(),
            FLEET_LEASE_SECS,
            &args,
            &env,
        );
        process.data = Some(data);
        process
    }

    /// Starts `kerb <role> …` on a free port with a lease of `lease_secs` (and `env`), and
    /// waits for its listening line.
    fn start_with_lease(
        role: &str,
        database_url: &str,
        data_dir: &Path,
        lease_secs: u64,
        extra: &[&str],
        env: &[(&str, String)],
    ) -> Process {
        let mut child = Command::new(env!("CARGO_BIN_EXE_kerb"))
            .arg(role)
            .args(["--bind", "127.0.0.1:0", "--tick-ms", "100"])
            .args(["--lease-secs", &lease_secs.to_string()])
            .args(["--database-url", database_url])
            .arg("--data-dir")
            .arg(data_dir)
            .args(extra)
            .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
            .env_remove("KERB_TOKEN")
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("kerb starts");
        let address = listening_address(&mut child);
        Process {
            child,
            address,
            data: None,
        }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn signal(&self, signal: libc::c_int) {
        // SAFETY: kill(2) on our own child, which keeps its pid until we wait for it.
        assert_eq!(unsafe { libc::kill(self.pid() as libc::pid_t, signal) }, 0);
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The worker process a lease owner name belongs to (`worker-<pid>-<id>`).
fn owner_pid(owner: &str) -> u32 {
    owner
        .split('-')
        .nth(1)
        .and_then(|p| p.parse().ok())
        .expect("worker-<pid>-<id>")
}

/// Collects one job's SSE stream, from `Last-Event-ID: resume` if given, until its final
/// status or, with `most`, that many events: (event name, id) pairs.
async fn collect_events(
    client: reqwest::Client,
    url: String,
    resume: Option<String>,
    most: Option<usize>,
) -> Vec<(String, String)> {
    let mut request = client.get(url);
    if let Some(id) = resume {
        request = request.header("last-event-id", id);
    }
    let mut response = request.send().await.expect("the stream opens");
    let mut seen = Vec::new();
    let mut buffer = String::new();
    let (mut event, mut id) = (String::new(), String::new());
    while let Some(chunk) = response.chunk().await.expect("the stream reads") {
        buffer.push_str(&String::from_utf8_lossy(&chunk));
        while let Some(end) = buffer.find('\n') {
            let line: String = buffer.drain(..=end).collect();
            let line = line.trim_end();
            if let Some(name) = line.strip_prefix("event:") {
                event = name.trim().to_string();
            } else if let Some(value) = line.strip_prefix("id:") {
                id = value.trim().to_string();
            } else if line.is_empty() && !event.is_empty() {
                seen.push((std::mem::take(&mut event), std::mem::take(&mut id)));
                if most == Some(seen.len()) {
                    return seen;
                }
            }
        }
    }
    seen
}

/// The (episode, epoch, written at) of each stored episode of a job.
async fn episode_writes(pool: &sqlx::AnyPool, job: &str) -> Vec<(i64, i64, String)> {
    let columns = Backend::Postgres.columns("episode, lease_epoch, updated_at");
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "SELECT {columns} FROM episodes WHERE job_id = $1 \
         UNION ALL SELECT {columns} FROM checkpoints WHERE job_id = $1 \
         UNION ALL SELECT {columns} FROM evaluations WHERE job_id = $1"
    )))
    .bind(job)
    .fetch_all(pool)
    .await
    .unwrap()
    .into_iter()
    .map(|r| (r.get(0), r.get(1), r.get(2)))
    .collect()
}

/// Claims never overlap: each ended, and the next began at or after the end of the last.
fn assert_held_by_one_at_a_time(job: &str, claims: &[ClaimRow]) {
    for pair in claims.windows(2) {
        let ended = pair[0].ended_at.as_deref().expect("an earlier claim ended");
        assert!(
            ended <= pair[1].claimed_at.as_str(),
            "job {job}: claim {:?} overlaps {:?}",
            pair[0],
            pair[1]
        );
    }
    assert!(
        claims.iter().all(|c| c.ended_at.is_some()),
        "{job}: {claims:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fleet_survives_a_killed_and_a_frozen_worker() {
    let test = "a_fleet_survives_a_killed_and_a_frozen_worker";
    let Some((_database, url)) = Scratch::postgres(test).await else {
        return;
    };
    let Some(s3) = S3Server::start(test) else {
        return;
    };
    let api = Process::start_in_fleet("serve", &url, &s3, &["--workers", "0"]);
    let workers: Vec<Process> = (0..3)
        .map(|_| Process::start_in_fleet("worker", &url, &s3, &[]))
        .collect();
    let store = Store::connect(&url).await.unwrap();
    let client = reqwest::Client::new();
    let health = client
        .get(format!("{}/readyz", workers[0].address))
        .send()
        .await
        .unwrap();
    assert_eq!(health.status(), 200);
    let absent = client
        .get(format!("{}/v1/jobs", workers[0].address))
        .send()
        .await
        .unwrap();
    assert_eq!(absent.status(), 404, "a worker serves no API");

    let mut ids = Vec::new();
    for seed in [0, 1, 2, 0, 1, 2] {
        ids.push(submit(&client, &api.address, &job(seed)).await);
    }
    // A client of the API (which runs no job) reads a job's first events, drops the
    // connection, and reconnects with the last id it saw.
    let events_url = format!("{}/v1/jobs/{}/events", api.address, ids[0]);
    let stream = tokio::spawn({
        let client = client.clone();
        async move {
            let mut seen = collect_events(client.clone(), events_url.clone(), None, Some(12)).await;
            let last = seen.last().map(|(_, id)| id.clone());
            seen.extend(collect_events(client, events_url, last, None).await);
            seen
        }
    });

    // Once each worker is a few episodes into a job: kill one, freeze another.
    let running = wait_until(
        "three jobs a few episodes in",
        Duration::from_secs(60),
        || async {
            let mut held = HashMap::new();
            for id in &ids {
                let row = store.job(id).await.unwrap()?;
                if let (Some(owner), true) = (row.lease_owner.clone(), row.episodes_done >= 3) {
                    held.insert(owner_pid(&owner), (id.clone(), row.lease_epoch));
                }
            }
            (held.len() == 3).then_some(held)
        },
    )
    .await;
    let (killed, frozen) = (&workers[0], &workers[1]);
    let (killed_job, _) = running[&killed.pid()].clone();
    let (frozen_job, frozen_epoch) = running[&frozen.pid()].clone();
    killed.signal(libc::SIGKILL);
    frozen.signal(libc::SIGSTOP);
    // The frozen worker's lease expires and another worker takes its job over.
    wait_until(
        "the frozen worker's job to be taken over",
        Duration::from_secs(120),
        || async {
            let row = store.job(&frozen_job).await.unwrap()?;
            (row.lease_epoch > frozen_epoch && row.lease_owner.is_some()).then_some(())
        },
    )
    .await;
    frozen.signal(libc::SIGCONT);

    wait_all_succeeded(&store, &ids, Duration::from_secs(300)).await;

    let pool = sqlx::AnyPool::connect(&url).await.unwrap();
    let mut by_seed: HashMap<u64, Vec<Vec<String>>> = HashMap::new();
    for (index, id) in ids.iter().enumerate() {
        assert_each_episode_once(&store, id, EPISODES).await;
        let episodes = store.episodes(id).await.unwrap();
        // Every column but the wall time, which no two runs share.
        let rows = episodes
            .iter()
            .map(|e| {
                format!(
                    "{:?}",
                    kerb_agent::run::EpisodeRecord {
                        wall_time_s: 0.0,
                        ..e.clone()
                    }
                )
            })
            .collect();
        by_seed.entry([0, 1, 2][index % 3]).or_default().push(rows);

        let claims = store.claims(id).await.unwrap();
        assert_held_by_one_at_a_time(id, &claims);
        let window: HashMap<i64, (String, String)> = claims
            .iter()
            .map(|c| (c.epoch, (c.claimed_at.clone(), c.ended_at.clone().unwrap())))
            .collect();
        for (episode, epoch, written) in episode_writes(&pool, id).await {
            let (from, until) = &window[&epoch];
            assert!(
                from <= &written && &written <= until,
                "job {id}: row of episode {episode} written at {written} under epoch {epoch}, \
                 held {from}..{until}"
            );
        }
    }
    for (seed, runs) in &by_seed {
        assert_eq!(runs[0], runs[1], "seed {seed}: the two runs differ");
    }
    for (job, pid) in [(&killed_job, killed.pid()), (&frozen_job, frozen.pid())] {
        let claims = store.claims(job).await.unwrap();
        let lost = claims.iter().find(|c| owner_pid(&c.owner) == pid).unwrap();
        assert_eq!(lost.outcome.as_deref(), Some("expired"), "{claims:?}");
        assert!(claims.len() >= 2, "{claims:?}");
    }
    // The woken worker is alive and well, and kept working.
    let health = client
        .get(format!("{}/healthz", frozen.address))
        .send()
        .await
        .unwrap();
    assert_eq!(health.status(), 200);

    // The API ran nothing itself, yet its stream carried every episode of a job, once each,
    // across the reconnection.
    let events = stream.await.unwrap();
    let episode_ids: Vec<&str> = events
        .iter()
        .filter(|(name, _)| name == "episode")
        .map(|(_, id)| id.as_str())
        .collect();
    let expected: Vec<String> = (1..=EPISODES).map(|n| format!("{n}.0")).collect();
    assert_eq!(episode_ids, expected);
    assert_eq!(events.last().map(|(name, _)| name.as_str()), Some("status"));

    // Artifacts through S3: the API (no job files of its own) serves a checkpoint a worker
    // wrote; an evaluation of it (with another job's checkpoint as an ensemble member, which
    // the worker fetches too) runs on some worker and its GIF comes back the same way.
    let listed: Value = client
        .get(format!("{}/v1/jobs/{}/checkpoints", api.address, ids[0]))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let latest = listed["checkpoints"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["kind"] == "latest")
        .expect("a latest checkpoint")
        .clone();
    let file = client
        .get(format!(
            "{}{}",
            api.address,
            latest["download"].as_str().unwrap()
        ))
        .send()
        .await
        .unwrap();
    assert_eq!(file.status(), 200);
    let bytes = file.bytes().await.unwrap();
    assert_eq!(bytes.len() as i64, latest["size_bytes"].as_i64().unwrap());
    let eval = json!({"kind": "eval", "episodes": 1, "record": true,
                      "hyperparameters": {"max_episode_steps": 40},
                      "checkpoint": {"job_id": ids[0], "which": "latest"},
                      "ensemble": [{"job_id": ids[1], "which": "latest"}]});
    let eval_id = submit(&client, &api.address, &eval).await;
    wait_until("the evaluation", Duration::from_secs(120), || async {
        let row = store.job(&eval_id).await.unwrap()?;
        assert_ne!(row.status, JobStatus::Failed, "{row:?}");
        (row.status == JobStatus::Succeeded).then_some(())
    })
    .await;
    let gif = client
        .get(format!("{}/v1/jobs/{eval_id}/replay.gif", api.address))
        .send()
        .await
        .unwrap();
    assert_eq!(gif.status(), 200);
    assert_eq!(&gif.bytes().await.unwrap()[..3], b"GIF");
    // Cancel and resume reach whichever worker runs the job: the API only writes the store.
    let long = submit(&client, &api.address, &job_lasting(1_000_000)).await;
    for round in 0..2 {
        wait_until(
            "the long job to run on a worker",
            Duration::from_secs(60),
            || async {
                let row = store.job(&long).await.unwrap()?;
                (row.status == JobStatus::Running && row.episodes_done > 0).then_some(())
            },
        )
        .await;
        let url = format!("{}/v1/jobs/{long}/cancel", api.address);
        assert_eq!(
            client.post(url).send().await.unwrap().status(),
            200,
            "round {round}"
        );
        wait_until(
            "the worker to cancel it",
            Duration::from_secs(30),
            || async {
                let row = store.job(&long).await.unwrap()?;
                (row.status == JobStatus::Cancelled).then_some(())
            },
        )
        .await;
        if round == 0 {
            let url = format!("{}/v1/jobs/{long}/resume", api.address);
            assert_eq!(client.post(url).send().await.unwrap().status(), 200);
        }
    }
    let episodes = store.episodes(&long).await.unwrap();
    let numbers: Vec<u64> = episodes.iter().map(|e| e.episode).collect();
    assert_eq!(
        numbers,
        (0..numbers.len() as u64).collect::<Vec<_>>(),
        "resumed where it stopped"
    );

    // Deleting a job deletes its objects: its checkpoint is gone for every machine.
    let deleted = client
        .delete(format!("{}/v1/jobs/{}", api.address, ids[0]))
        .send()
        .await
        .unwrap();
    assert_eq!(deleted.status(), 204);
    let objects = |job: String| {
        let url = format!(
            "{}/{TEST_BUCKET}?list-type=2&prefix=fleet/jobs/{job}/",
            s3.endpoint
        );
        let client = client.clone();
        async move {
            let listing = client.get(url).send().await.unwrap().text().await.unwrap();
            listing.matches("<Key>").count()
        }
    };
    assert_eq!(objects(ids[0].clone()).await, 0);
    assert!(objects(ids[1].clone()).await > 0);
    drop(api);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_outage_of_20_s_loses_nothing() {
    let Some(database) = ThrowawayPostgres::start("a_database_outage_of_20_s_loses_nothing") else {
        return;
    };
    let data = tempfile::tempdir().unwrap();
    // A lease longer than the outage: the worker keeps its job through it.
    let server = Process::start_with_lease("serve", &database.url, data.path(), 30, &[], &[]);
    let client = reqwest::Client::new();
    let get = |path: String| {
        let client = client.clone();
        let url = format!("{}{path}", server.address);
        async move { client.get(url).send().await.unwrap() }
    };
    let id = submit(&client, &server.address, &job(3)).await;
    wait_until("a few episodes", Duration::from_secs(60), || async {
        let job: Value = get(format!("/v1/jobs/{id}")).await.json().await.unwrap();
        (job["progress"]["episodes_done"].as_i64().unwrap_or(0) >= 5).then_some(())
    })
    .await;

    database.stop().unwrap();
    let down = Instant::now();
    for path in ["/readyz".to_string(), format!("/v1/jobs/{id}")] {
        let response = get(path.clone()).await;
        assert_eq!(response.status(), 503, "{path}");
        let body: Value = response.json().await.unwrap();
        assert_eq!(body["error"]["code"], "not_ready", "{path}: {body}");
    }
    tokio::time::sleep(Duration::from_secs(20).saturating_sub(down.elapsed())).await;
    database.start_again().unwrap();

    let job: Value = wait_until("the job to finish", Duration::from_secs(180), || async {
        let response = get(format!("/v1/jobs/{id}")).await;
        if response.status() != 200 {
            return None;
        }
        let job: Value = response.json().await.unwrap();
        let status = job["status"].as_str().unwrap_or("").to_string();
        assert_ne!(status, "failed", "{job}");
        (status == "succeeded").then_some(job)
    })
    .await;
    assert_eq!(job["progress"]["episodes_done"], EPISODES, "{job}");
    assert_eq!(
        job["attempts"], 1,
        "the worker kept its job through the outage: {job}"
    );
    let store = Store::connect(&database.url).await.unwrap();
    let numbers: Vec<u64> = store
        .episodes(&id)
        .await
        .unwrap()
        .iter()
        .map(|e| e.episode)
        .collect();
    assert_eq!(numbers, (0..EPISODES).collect::<Vec<_>>());
    assert_eq!(get("/readyz".into()).await.status(), 200);
}

/// `kerb serve` with `args` (and `env`): it must exit non-zero within `limit`, saying `cause`.
fn assert_refuses(args: &[&str], env: &[(&str, String)], cause: &str) {
    let data = tempfile::tempdir().unwrap();
    let started = Instant::now();
    let output = Command::new(env!("CARGO_BIN_EXE_kerb"))
        .args(["serve", "--bind", "127.0.0.1:0"])
        .arg("--data-dir")
        .arg(data.path())
        .args(args)
        .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "{args:?} started");
    assert!(stderr.contains(cause), "{args:?}: {stderr}");
    assert!(
        started.elapsed() < Duration::from_secs(30),
        "{args:?} took {:?}",
        started.elapsed()
    );
}

#[test]
fn stores_it_cannot_use_stop_a_start_with_the_cause() {
    assert_refuses(
        &["--database-url", "mysql://root@127.0.0.1/test"],
        &[],
        "not a database URL",
    );
    assert_refuses(
        &["--database-url", "postgres://kerb:secret@127.0.0.1:1/kerb"],
        &[],
        "Failed to open the database postgres://kerb:***@127.0.0.1:1/kerb",
    );
    assert_refuses(
        &["--artifacts", "gs://bucket"],
        &[],
        "not an artifact store kerb knows",
    );
    let nowhere = [
        ("AWS_ACCESS_KEY_ID", "x".to_string()),
        ("AWS_SECRET_ACCESS_KEY", "y".to_string()),
        ("AWS_REGION", "us-east-1".to_string()),
        ("AWS_ENDPOINT_URL", "http://127.0.0.1:1".to_string()),
        ("AWS_ALLOW_HTTP", "true".to_string()),
    ];
    assert_refuses(&["--artifacts", "s3://kerb/x"], &nowhere, "cannot be used");
    let test = "stores_it_cannot_use_stop_a_start_with_the_cause";
    if let Some(s3) = S3Server::start(test) {
        assert_refuses(
            &["--artifacts", "s3://no-such-bucket/x"],
            &s3.env(),
            "NoSuchBucket",
        );
    }
    if let Some(s3) = S3Server::start_refusing_credentials(test) {
        assert_refuses(&["--artifacts", &s3.url("x")], &s3.env(), "403 Forbidden");
    }
}

/// `summary.json` (or the API's `summary`) without the wall times, which no two runs share.
fn without_times(mut summary: Value) -> Value {
    for arm in summary["arms"].as_array_mut().unwrap() {
        for run in arm["runs"].as_array_mut().unwrap() {
            run.as_object_mut().unwrap().remove("wall_s");
        }
    }
    summary
}

/// The smoke experiment (`experiments/smoke.toml`: 3 arms × 3 seeds, two arms sharing their
/// runs) on the fleet: an API and two workers on PostgreSQL and S3. The API is killed with
/// SIGKILL once the first training has succeeded, and a worker mid-job; both come back. The
/// experiment must finish with every run's job made once, and its summary must be the one
/// `kerb experiment run` makes of the same spec on one machine, all but the times.
#[tokio::test]
async fn an_experiment_on_the_fleet_survives_kills_and_equals_the_local_run() {
    let test = "an_experiment_on_the_fleet_survives_kills_and_equals_the_local_run";
    let Some((_database, url)) = Scratch::postgres(test).await else {
        return;
    };
    let Some(s3) = S3Server::start(test) else {
        return;
    };
    let spec_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/smoke.toml");
    let spec: Value = toml::from_str(&std::fs::read_to_string(&spec_path).unwrap()).unwrap();
    let mut api = Process::start_in_fleet("serve", &url, &s3, &["--workers", "0"]);
    let mut workers: Vec<Process> = (0..2)
        .map(|_| Process::start_in_fleet("worker", &url, &s3, &[]))
        .collect();
    let store = Store::connect(&url).await.unwrap();
    let client = reqwest::Client::new();
    let response = client
        .post(format!("{}/v1/experiments", api.address))
        .json(&spec)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 201);
    let id = response.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let training = |arm: &str, seed: u64| format!("experiment/{id}/train/{arm}/seed-{seed}");

    // The API dies once the first training has succeeded, with its evaluations perhaps not
    // yet made; a worker dies a few episodes into a training.
    let first = training("kerb", 0);
    wait_until("the first training", Duration::from_secs(120), || async {
        let row = store.job_by_submission_id(&first).await.unwrap()?;
        (row.status == JobStatus::Succeeded).then_some(())
    })
    .await;
    api.signal(libc::SIGKILL);
    let victim = wait_until(
        "a training a few episodes in",
        Duration::from_secs(120),
        || async {
            for key in [
                training("gamma-099", 0),
                training("kerb", 1),
                training("gamma-099", 1),
            ] {
                let row = store.job_by_submission_id(&key).await.unwrap()?;
                if let (Some(owner), true) = (row.lease_owner.clone(), row.episodes_done >= 1) {
                    return Some(owner_pid(&owner));
                }
            }
            None
        },
    )
    .await;
    let index = workers.iter().position(|w| w.pid() == victim).unwrap();
    workers[index].signal(libc::SIGKILL);
    workers[index] = Process::start_in_fleet("worker", &url, &s3, &[]);
    api = Process::start_in_fleet("serve", &url, &s3, &["--workers", "0"]);

    let path = format!("{}/v1/experiments/{id}", api.address);
    let done = wait_until("the experiment", Duration::from_secs(300), || async {
        let view: Value = client.get(&path).send().await.ok()?.json().await.ok()?;
        assert_ne!(view["status"], "failed", "{view}");
        (view["status"] == "succeeded").then_some(view)
    })
    .await;
    // 6 trainings (kerb-best shares kerb's) and 9 × 2 evaluations, each made once.
    let jobs = store.all_jobs().await.unwrap();
    let ours = |kind: &str| {
        jobs.iter()
            .filter(|j| {
                j.submission_id
                    .as_deref()
                    .is_some_and(|s| s.starts_with(&format!("experiment/{id}/{kind}/")))
            })
            .count()
    };
    assert_eq!((ours("train"), ours("eval"), jobs.len()), (6, 18, 24));
    assert!(jobs.iter().all(|j| j.status == JobStatus::Succeeded));
    let report = client
        .get(format!("{path}/report.md"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        report.contains("## Experiment `smoke` (9 of 9 runs)"),
        "{report}"
    );

    let local = tempfile::tempdir().unwrap();
    let out = local.path().join("smoke");
    let status = Command::new(env!("CARGO_BIN_EXE_kerb"))
        .args(["experiment", "run"])
        .arg(&spec_path)
        .arg("--out")
        .arg(&out)
        .args(["--parallel", "2", "--threads", "1"])
        .env("RAYON_NUM_THREADS", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    let summary: Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(
        without_times(done["summary"].clone()),
        without_times(summary)
    );
}

/// Seconds on the database's clock, as a number (`sql` is an expression of `timestamptz`).
async fn database_seconds(pool: &sqlx::AnyPool, sql: &str, job: &str) -> f64 {
    sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
        "SELECT CAST(EXTRACT(EPOCH FROM {sql}) AS DOUBLE PRECISION) FROM jobs WHERE id = $1"
    )))
    .bind(job)
    .fetch_one(pool)
    .await
    .unwrap()
}

/// How far a process's wall clock is from the database's, in seconds: the `Date` header of
/// its health endpoint's answer (its own clock, to the second) against the server's `now()`.
async fn clock_offset(client: &reqwest::Client, pool: &sqlx::AnyPool, process: &Process) -> f64 {
    let response = client
        .get(format!("{}/healthz", process.address))
        .send()
        .await
        .unwrap();
    let date = response.headers()["date"].to_str().unwrap().to_string();
    sqlx::query_scalar(
        "SELECT CAST(EXTRACT(EPOCH FROM (CAST($1 AS TIMESTAMPTZ) - now())) AS DOUBLE PRECISION)",
    )
    .bind(date)
    .fetch_one(pool)
    .await
    .unwrap()
}

/// Issue 37: a worker whose clock ran 120 s ahead took a healthy worker's job 1.3 s after
/// joining, since leases were written and compared on each worker's clock. Here a healthy
/// worker holds two jobs; a worker 10 minutes ahead and one 10 minutes behind join and take a
/// queued job each. For several leases' time every job stays with its one claim (no steal
/// either way); then both skewed workers are SIGKILLed, and each one's lease must end, on the
/// database's clock, one lease length after its last heartbeat, no later, and its job come
/// back to the queue at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn workers_with_clocks_10_minutes_off_steal_nothing_and_expire_on_time() {
    let test = "workers_with_clocks_10_minutes_off_steal_nothing_and_expire_on_time";
    let Some(faketime) = FakeTime::find(test) else {
        return;
    };
    let Some((_database, url)) = Scratch::postgres(test).await else {
        return;
    };
    let Some(s3) = S3Server::start(test) else {
        return;
    };
    let started = Instant::now();
    let lease = FLEET_LEASE_SECS as f64;
    let api = Process::start_in_fleet("serve", &url, &s3, &["--workers", "0"]);
    let healthy = Process::start_in_fleet("worker", &url, &s3, &["--workers", "2"]);
    let store = Store::connect(&url).await.unwrap();
    let pool = sqlx::AnyPool::connect(&url).await.unwrap();
    let client = reqwest::Client::new();
    let holder = |id: String| {
        let store = store.clone();
        async move {
            let row = store.job(&id).await.unwrap()?;
            let owner = row.lease_owner.as_deref().map(owner_pid)?;
            (row.episodes_done >= 1).then_some((owner, row.lease_epoch))
        }
    };

    let mut jobs = Vec::new();
    for _ in 0..2 {
        jobs.push(submit(&client, &api.address, &job_lasting(1_000_000)).await);
    }
    for id in &jobs {
        let held = wait_until("the healthy worker's jobs", Duration::from_secs(60), || {
            holder(id.clone())
        })
        .await;
        assert_eq!(held, (healthy.pid(), 1));
    }

    let skewed: Vec<(&str, Process)> = [("ahead", 600), ("behind", -600)]
        .into_iter()
        .map(|(name, seconds)| {
            let env = faketime.env(seconds);
            let process =
                Process::start_in_fleet_with_env("worker", &url, &s3, &["--workers", "1"], env);
            (name, process)
        })
        .collect();
    for ((name, process), expected) in skewed.iter().zip([600.0, -600.0]) {
        let offset = clock_offset(&client, &pool, process).await;
        eprintln!("{name}: its clock is {offset:+.1} s from the database's");
        assert!((offset - expected).abs() < 5.0, "{name}: {offset:+.1} s");
    }
    // Each skewed worker takes a queued job of its own, and runs it under its lease.
    for _ in 0..2 {
        jobs.push(submit(&client, &api.address, &job_lasting(1_000_000)).await);
    }
    let mut holders = HashMap::new();
    for id in &jobs {
        let held = wait_until("every job running", Duration::from_secs(60), || {
            holder(id.clone())
        })
        .await;
        holders.insert(id.clone(), held);
    }
    let pids = |of: &[u32]| {
        jobs.iter()
            .filter(|id| of.contains(&holders[*id].0))
            .count()
    };
    assert_eq!(pids(&[healthy.pid()]), 2, "{holders:?}");
    for (name, process) in &skewed {
        assert_eq!(pids(&[process.pid()]), 1, "{name}: {holders:?}");
    }
    // Three leases' time, every job watched: no claim but the first, no owner changed.
    let watch = Instant::now();
    while watch.elapsed() < Duration::from_secs_f64(3.0 * lease) {
        for id in &jobs {
            let claims = store.claims(id).await.unwrap();
            let row = store.job(id).await.unwrap().unwrap();
            assert_eq!(claims.len(), 1, "job {id} was taken over: {claims:?}");
            assert_eq!(
                (row.lease_owner.as_deref().map(owner_pid), row.lease_epoch),
                (Some(holders[id].0), 1),
                "job {id}"
            );
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    eprintln!(
        "4 jobs, 4 claims, none taken over in {:.1} s of skewed workers beside the healthy one",
        watch.elapsed().as_secs_f64()
    );

    // Killed, the skewed workers' leases end one lease after their last heartbeat, on the
    // database's clock.
    for (name, process) in &skewed {
        let id = jobs
            .iter()
            .find(|id| holders[*id].0 == process.pid())
            .unwrap()
            .clone();
        process.signal(libc::SIGKILL);
        let killed: f64 =
            sqlx::query_scalar("SELECT CAST(EXTRACT(EPOCH FROM now()) AS DOUBLE PRECISION)")
                .fetch_one(&pool)
                .await
                .unwrap();
        let claim = wait_until(
            "the killed worker's lease to end",
            Duration::from_secs(30),
            || async {
                let claims = store.claims(&id).await.unwrap();
                claims[0].ended_at.is_some().then(|| claims[0].clone())
            },
        )
        .await;
        assert_eq!(
            claim.outcome.as_deref(),
            Some("expired"),
            "{name}: {claim:?}"
        );
        let row = store.job(&id).await.unwrap().unwrap();
        assert_eq!(row.status, JobStatus::Queued, "{name}: {row:?}");
        let beat = database_seconds(&pool, "heartbeat_at", &id).await;
        let ended: f64 = sqlx::query_scalar(
            "SELECT CAST(EXTRACT(EPOCH FROM ended_at) AS DOUBLE PRECISION) FROM claims \
             WHERE job_id = $1 AND epoch = 1",
        )
        .bind(&id)
        .fetch_one(&pool)
        .await
        .unwrap();
        let requeued = database_seconds(&pool, "updated_at", &id).await;
        eprintln!(
            "{name}: killed at database time {killed:.3}; last heartbeat {:+.3} s, lease ended \
             {:+.3} s (lease {lease} s), job re-queued {:+.3} s",
            beat - killed,
            ended - killed,
            requeued - killed
        );
        assert!(
            (ended - beat - lease).abs() < 0.002,
            "{name}: the lease ran {:.3} s from the last heartbeat",
            ended - beat
        );
        assert!(
            ended <= killed + lease + 0.25 && ended >= killed + lease - 1.0,
            "{name}: the lease ended {:+.3} s after the kill",
            ended - killed
        );
        assert!(
            requeued >= ended && requeued <= ended + 1.0,
            "{name}: re-queued {:+.3} s after its lease ended",
            requeued - ended
        );
    }
    // The healthy worker kept its jobs throughout.
    for id in jobs.iter().filter(|id| holders[*id].0 == healthy.pid()) {
        assert_eq!(store.claims(id).await.unwrap().len(), 1, "job {id}");
    }
    eprintln!("{test}: {:.1} s", started.elapsed().as_secs_f64());
    drop(api);
}
