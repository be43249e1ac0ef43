//! The container image, for real: the repository's Dockerfile built with podman (by
//! `scripts/container.sh build --binary`, its runtime stage fed the kerb this test run built),
//! then run.
//!
//! - One container on a named volume, as the README runs it (`-p …:8080 -v <volume>:/data`):
//!   it runs as uid 10001, answers `/healthz` and `/readyz`, passes its HEALTHCHECK (kept
//!   because the image is built in Docker's format), writes logs without ANSI codes, trains a
//!   job; `podman stop` (SIGTERM) drains it well within the grace period while a second job
//!   runs; a new container on the same volume (logging JSON) still has the first job and
//!   resumes the second, whose episodes must equal the first's row for row, all columns but
//!   the wall time.
//! - The fleet: an API container and two worker containers (host network) on one PostgreSQL
//!   database (the machine's server, `KERB_TEST_POSTGRES_URL`) and one S3 store (moto, in a
//!   container of its own made by `scripts/container.sh moto`); a worker container is killed
//!   with SIGKILL mid-job. Every job must succeed, every episode stored exactly once, the jobs
//!   run twice agree row for row, and the killed worker's claim must have expired.
//!
//! Needs podman (`scripts/container.sh setup`, as `.ci/run` runs it): skipped, and said so,
//! without, unless `KERB_REQUIRE_SERVICES` is set: then it fails.

// Shared with the other fleet tests, which use what this one does not.
#[allow(dead_code)]
#[path = "common/fleet_http.rs"]
mod fleet_http;

use fleet_http::{assert_each_episode_once, submit, wait_all_succeeded, wait_until};
use kerb_service::store::Store;
use kerb_service::testing::{Scratch, TEST_BUCKET, needed};
use serde_json::{Value, json};
use std::collections::{BTreeSet, HashMap};
use std::path::Path;
use std::process::{Command, Output};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The tag the image is built under for these tests.
const IMAGE: &str = "localhost/kerb:test";

/// The grace period `podman stop` is given; the drain must take much less.
const GRACE_SECS: u64 = 30;

/// Runs `podman args`, returning its output whatever its status.
fn podman_output(args: &[&str]) -> Output {
    Command::new("podman")
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("podman {args:?}: {e}"))
}

/// Runs `podman args`; its stdout, trimmed, or a panic with its stderr.
fn podman(args: &[&str]) -> String {
    let output = podman_output(args);
    assert!(
        output.status.success(),
        "podman {args:?} failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).trim().to_string()
}

/// Whether podman can run a container here; why not, if it cannot.
fn podman_works() -> Result<(), String> {
    let info = Command::new("podman")
        .args(["info", "--format", "{{.Host.OCIRuntime.Name}}"])
        .output()
        .map_err(|e| format!("no podman ({e}); scripts/container.sh setup installs it"))?;
    if !info.status.success() {
        return Err(format!(
            "podman cannot run here: {}",
            String::from_utf8_lossy(&info.stderr).trim()
        ));
    }
    Ok(())
}

/// Builds the image once for every test of this binary (the Dockerfile's runtime stage, fed
/// the kerb this test run built); `None` when podman is missing and services are not required.
fn image(test: &str) -> Option<&'static str> {
    static BUILT: OnceLock<Result<(), String>> = OnceLock::new();
    let built = BUILT.get_or_init(|| {
        podman_works()?;
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/container.sh");
        let started = Instant::now();
        let output = Command::new(script)
            .args([
                "build",
                "--binary",
                env!("CARGO_BIN_EXE_kerb"),
                "--tag",
                IMAGE,
            ])
            .output()
            .map_err(|e| e.to_string())?;
        // Podman works, so a failed build is a failure, not a reason to skip.
        assert!(
            output.status.success(),
            "scripts/container.sh build failed:\n{}",
            String::from_utf8_lossy(&output.stderr)
        );
        eprintln!("image {IMAGE} built in {:.1?}", started.elapsed());
        Ok(())
    });
    needed(test, built.clone()).map(|()| IMAGE)
}

/// What a test made in podman, removed on drop (containers with their anonymous volumes,
/// then named volumes), however the test ends.
struct Made {
    prefix: String,
    containers: Vec<String>,
    volumes: Vec<String>,
}

impl Made {
    fn new(what: &str) -> Made {
        Made {
            prefix: format!("kerb-test-{what}-{}", &uuid_like()[..8]),
            containers: Vec::new(),
            volumes: Vec::new(),
        }
    }

    /// A name of this test's own.
    fn name(&self, role: &str) -> String {
        format!("{}-{role}", self.prefix)
    }

    /// `podman run -d --name <name> args…`: the container's name.
    fn run(&mut self, role: &str, args: &[&str]) -> String {
        let name = self.name(role);
        let mut all = vec!["run", "-d", "--name", &name];
        all.extend_from_slice(args);
        podman(&all);
        self.containers.push(name.clone());
        name
    }

    fn volume(&mut self, role: &str) -> String {
        let name = self.name(role);
        podman(&["volume", "create", &name]);
        self.volumes.push(name.clone());
        name
    }
}

impl Drop for Made {
    fn drop(&mut self) {
        for container in &self.containers {
            let _ = podman_output(&["rm", "-f", "-v", "-t", "0", container]);
        }
        for volume in &self.volumes {
            let _ = podman_output(&["volume", "rm", "-f", volume]);
        }
    }
}

/// A random hex string (from the kernel), for names no other run shares.
fn uuid_like() -> String {
    let bytes = std::fs::read("/proc/sys/kernel/random/uuid").unwrap();
    String::from_utf8_lossy(&bytes).trim().replace('-', "")
}

/// A container's logs: (stdout, stderr).
fn logs(container: &str) -> (String, String) {
    let output = podman_output(&["logs", container]);
    (
        String::from_utf8_lossy(&output.stdout).into_owned(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

/// The address a kerb container prints first on its stdout (`kerb listening on http://…`).
fn listening_address(container: &str) -> String {
    let start = Instant::now();
    loop {
        let (stdout, stderr) = logs(container);
        if let Some(line) = stdout.lines().find(|l| l.starts_with("kerb listening on ")) {
            return line.rsplit(' ').next().unwrap().to_string();
        }
        let state = podman(&["inspect", container, "--format", "{{.State.Status}}"]);
        assert!(
            state == "running" && start.elapsed() < Duration::from_secs(60),
            "{container} ({state}) printed no address:\n{stdout}\n{stderr}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A training job of some seconds: the seed preset, short episodes, small updates.
fn job(seed: u64, episodes: u64) -> Value {
    json!({
        "kind": "train",
        "preset": "seed",
        "seed": seed,
        "episodes": episodes,
        "hyperparameters": {
            "max_episode_steps": 200, "batch_size": 16, "buffer_size": 2048, "learning_starts": 32
        }
    })
}

async fn get_json(client: &reqwest::Client, url: &str) -> Option<Value> {
    let response = client.get(url).send().await.ok()?;
    if response.status() != 200 {
        return None;
    }
    response.json().await.ok()
}

/// A job's episodes as the API gives them in CSV: the header, and each row with the
/// wall-time columns (which no two runs share) taken out.
async fn episode_rows(client: &reqwest::Client, base: &str, id: &str) -> (String, Vec<String>) {
    let csv = client
        .get(format!("{base}/v1/jobs/{id}/episodes?format=csv"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().expect("a CSV header").split(',').collect();
    let kept: Vec<usize> = (0..header.len())
        .filter(|&i| !header[i].starts_with("wall_time"))
        .collect();
    assert!(kept.len() < header.len(), "a wall-time column: {header:?}");
    let rows = lines
        .map(|line| {
            let cells: Vec<&str> = line.split(',').collect();
            assert_eq!(cells.len(), header.len(), "{line}");
            kept.iter().map(|&i| cells[i]).collect::<Vec<_>>().join(",")
        })
        .collect();
    (csv, rows)
}

/// The job's status and episodes done, from the API.
async fn progress(client: &reqwest::Client, base: &str, id: &str) -> Option<(String, i64)> {
    let job = get_json(client, &format!("{base}/v1/jobs/{id}")).await?;
    let status = job["status"].as_str()?.to_string();
    assert_ne!(status, "failed", "{job}");
    Some((status, job["progress"]["episodes_done"].as_i64()?))
}

/// The host port podman mapped to a container's port 8080.
fn mapped_address(container: &str) -> String {
    let mapping = podman(&["port", container, "8080"]);
    format!("http://{}", mapping.lines().next().unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_container_serves_trains_drains_and_resumes_on_its_volume() {
    let test = "one_container_serves_trains_drains_and_resumes_on_its_volume";
    let Some(image) = image(test) else {
        return;
    };
    let mut made = Made::new("one");
    // The image's HEALTHCHECK survived the build (Docker's format; OCI's has none).
    let check = podman(&[
        "image",
        "inspect",
        image,
        "--format",
        "{{.Config.Healthcheck}}",
    ]);
    assert!(
        check.contains("curl -fsS http://127.0.0.1:8080/healthz"),
        "{check}"
    );

    let volume = made.volume("data");
    let data = format!("{volume}:/data");
    // As the README runs it: the image's own command (serve, 0.0.0.0:8080, /data).
    let first = made.run("first", &["-p", "127.0.0.1::8080", "-v", &data, image]);
    let base = mapped_address(&first);
    let client = reqwest::Client::new();
    for path in ["/healthz", "/readyz"] {
        let url = format!("{base}{path}");
        wait_until(path, Duration::from_secs(30), || async {
            let response = client.get(&url).send().await.ok()?;
            (response.status() == 200).then_some(())
        })
        .await;
    }
    // Not root: the server itself (pid 1) runs as uid 10001, and owns its volume's files.
    let status = podman(&["exec", &first, "cat", "/proc/1/status"]);
    let uid = status.lines().find(|l| l.starts_with("Uid:")).unwrap();
    assert_eq!(
        uid.split_whitespace().skip(1).collect::<Vec<_>>(),
        ["10001"; 4],
        "{uid}"
    );
    let owner = podman(&["exec", &first, "stat", "-c", "%u", "/data/kerb.db"]);
    assert_eq!(owner, "10001");
    // The HEALTHCHECK passes on a serving container, and fails on one that serves nothing.
    let healthy = podman_output(&["healthcheck", "run", &first]);
    assert!(
        healthy.status.success(),
        "{}",
        String::from_utf8_lossy(&healthy.stderr)
    );
    assert_eq!(
        podman(&["inspect", &first, "--format", "{{.State.Health.Status}}"]),
        "healthy"
    );
    let idle = made.run("idle", &["--entrypoint", "sleep", image, "300"]);
    assert!(
        !podman_output(&["healthcheck", "run", &idle])
            .status
            .success()
    );

    // A job runs to its end; a second, the same, is stopped part-way by `podman stop`.
    let episodes = 120;
    let whole = submit(&client, &base, &job(0, episodes)).await;
    let started = Instant::now();
    wait_until("the first job", Duration::from_secs(240), || async {
        let (status, _) = progress(&client, &base, &whole).await?;
        (status == "succeeded").then_some(())
    })
    .await;
    eprintln!(
        "{episodes} episodes in the container: {:.1?}",
        started.elapsed()
    );
    let (whole_csv, whole_rows) = episode_rows(&client, &base, &whole).await;
    assert_eq!(whole_rows.len(), episodes as usize);

    let stopped = submit(&client, &base, &job(0, episodes)).await;
    let stopped_at = wait_until(
        "the second job part-way",
        Duration::from_secs(240),
        || async {
            let (status, done) = progress(&client, &base, &stopped).await?;
            assert_ne!(
                status, "succeeded",
                "the job ended before it could be stopped"
            );
            (status == "running" && done >= 10).then_some(done)
        },
    )
    .await;
    // The episodes stored so far, wall times and all: the next container must keep them,
    // going on from where this one stopped, not train them again.
    let (before_stop, _) = episode_rows(&client, &base, &stopped).await;
    let stop = Instant::now();
    podman(&["stop", "--time", &GRACE_SECS.to_string(), &first]);
    let drained = stop.elapsed();
    let exit = podman(&["inspect", &first, "--format", "{{.State.ExitCode}}"]);
    // 0: kerb exited by itself; podman's SIGKILL at the end of the grace period gives 137.
    assert_eq!(exit, "0", "kerb did not exit by itself on SIGTERM");
    assert!(
        drained < Duration::from_secs(GRACE_SECS / 2),
        "the drain took {drained:?}"
    );
    eprintln!("podman stop drained in {drained:.1?} ({stopped_at} episodes done)");
    let (stdout, stderr) = logs(&first);
    assert!(stderr.contains("SIGTERM: shutting down"), "{stderr}");
    for (stream, text) in [("stdout", &stdout), ("stderr", &stderr)] {
        assert!(!text.contains('\u{1b}'), "ANSI codes on {stream}:\n{text}");
    }

    // The container is replaced: a new one, on the same volume, logging JSON.
    podman(&["rm", &first]);
    let second = made.run(
        "second",
        &[
            "-p",
            "127.0.0.1::8080",
            "-v",
            &data,
            "-e",
            "KERB_LOG_FORMAT=json",
            image,
        ],
    );
    let base = mapped_address(&second);
    let resumed = wait_until(
        "the second job resumed",
        Duration::from_secs(240),
        || async {
            let job = get_json(&client, &format!("{base}/v1/jobs/{stopped}")).await?;
            assert_ne!(job["status"], "failed", "{job}");
            (job["status"] == "succeeded").then_some(job)
        },
    )
    .await;
    assert_eq!(
        resumed["attempts"], 2,
        "stopped once, resumed once: {resumed}"
    );
    // The first job is still there, as it was; the resumed one equals it, row for row.
    let (kept_csv, _) = episode_rows(&client, &base, &whole).await;
    assert_eq!(kept_csv, whole_csv);
    let (resumed_csv, resumed_rows) = episode_rows(&client, &base, &stopped).await;
    assert_eq!(resumed_rows, whole_rows, "the resumed job differs");
    let kept = before_stop.lines().count() - 1;
    assert!(kept >= 10, "{before_stop}");
    assert!(
        resumed_csv.starts_with(&before_stop),
        "the {kept} episodes done before the stop were not kept as they were"
    );

    let (_, stderr) = logs(&second);
    let lines: Vec<&str> = stderr.lines().collect();
    assert!(!lines.is_empty());
    for line in lines {
        let event: Value = serde_json::from_str(line)
            .unwrap_or_else(|e| panic!("not a JSON log line ({e}): {line}"));
        assert!(
            event["level"].is_string() && event["timestamp"].is_string(),
            "{line}"
        );
    }
    assert!(stderr.contains(r#""message":"job stopped""#), "{stderr}");
}

/// An S3 server (moto) in a container of its own on the host's network, with the tests'
/// bucket made: its endpoint.
async fn moto_container(made: &mut Made, client: &reqwest::Client) -> String {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/container.sh");
    let output = Command::new(script).arg("moto").output().unwrap();
    assert!(
        output.status.success(),
        "scripts/container.sh moto failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let image = String::from_utf8_lossy(&output.stdout).trim().to_string();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .unwrap()
        .port()
        .to_string();
    made.run(
        "s3",
        &["--network", "host", &image, "-H", "127.0.0.1", "-p", &port],
    );
    let endpoint = format!("http://127.0.0.1:{port}");
    let bucket = format!("{endpoint}/{TEST_BUCKET}");
    wait_until("moto's bucket", Duration::from_secs(60), || async {
        let response = client.put(&bucket).send().await.ok()?;
        assert_eq!(response.status(), 200);
        Some(())
    })
    .await;
    endpoint
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fleet_of_containers_survives_a_killed_worker() {
    let test = "a_fleet_of_containers_survives_a_killed_worker";
    let Some(image) = image(test) else {
        return;
    };
    let Some((_database, url)) = Scratch::postgres(test).await else {
        return;
    };
    let mut made = Made::new("fleet");
    let client = reqwest::Client::new();
    let s3 = moto_container(&mut made, &client).await;
    let env = [
        "AWS_ACCESS_KEY_ID=kerb-test".to_string(),
        "AWS_SECRET_ACCESS_KEY=kerb-test-secret".to_string(),
        "AWS_REGION=us-east-1".to_string(),
        format!("AWS_ENDPOINT_URL={s3}"),
        "AWS_ALLOW_HTTP=true".to_string(),
        format!("KERB_DATABASE_URL={url}"),
        format!("KERB_ARTIFACTS=s3://{TEST_BUCKET}/fleet"),
        "KERB_LEASE_SECS=2".to_string(),
        "KERB_TICK_MS=100".to_string(),
        "RAYON_NUM_THREADS=1".to_string(),
    ];
    // Host networking: the machine's PostgreSQL and the moto container on 127.0.0.1; each
    // kerb on a port of its choosing (port 0), read from its first stdout line.
    let start = |made: &mut Made, role: &str, args: &[&str]| {
        let mut all = vec!["--network", "host"];
        for pair in &env {
            all.extend(["-e", pair.as_str()]);
        }
        all.push(image);
        all.extend_from_slice(args);
        let name = made.run(role, &all);
        let address = listening_address(&name);
        (name, address)
    };
    let (_api, api) = start(
        &mut made,
        "api",
        &["serve", "--workers", "0", "--bind", "127.0.0.1:0"],
    );
    let workers: Vec<(String, String)> = ["worker-0", "worker-1"]
        .iter()
        .map(|role| start(&mut made, role, &["worker", "--bind", "127.0.0.1:0"]))
        .collect();
    for (_, address) in &workers {
        let ready = client
            .get(format!("{address}/readyz"))
            .send()
            .await
            .unwrap();
        assert_eq!(ready.status(), 200);
    }
    let store = Store::connect(&url).await.unwrap();

    let episodes = 60;
    let seeds = [0, 1, 0, 1];
    let mut ids = Vec::new();
    for seed in seeds {
        ids.push(submit(&client, &api, &job(seed, episodes)).await);
    }
    // Once both workers are a few episodes into a job, with most of it still to run, one
    // worker's container is killed.
    let held = wait_until(
        "two jobs a few episodes in",
        Duration::from_secs(120),
        || async {
            let mut owners = HashMap::new();
            for id in &ids {
                let row = store.job(id).await.unwrap()?;
                let part_way = (3..=episodes as i64 / 2).contains(&row.episodes_done);
                if let (Some(owner), true) = (row.lease_owner.clone(), part_way) {
                    owners.insert(owner, id.clone());
                }
            }
            (owners.len() == 2).then_some(owners)
        },
    )
    .await;
    let (victim, _) = &workers[0];
    podman(&["kill", "--signal", "KILL", victim]);
    let state = podman(&[
        "inspect",
        victim,
        "--format",
        "{{.State.Running}} {{.State.ExitCode}}",
    ]);
    assert_eq!(state, "false 137", "killed by SIGKILL");

    wait_all_succeeded(&store, &ids, Duration::from_secs(300)).await;

    let mut by_seed: HashMap<u64, Vec<Vec<String>>> = HashMap::new();
    for (id, seed) in ids.iter().zip(seeds) {
        assert_each_episode_once(&store, id, episodes).await;
        let (_, rows) = episode_rows(&client, &api, id).await;
        by_seed.entry(seed).or_default().push(rows);
    }
    for (seed, runs) in &by_seed {
        assert_eq!(runs[0], runs[1], "seed {seed}: the two runs differ");
    }
    // The killed worker's job: its claim expired, and another took it over.
    let expired: BTreeSet<String> = {
        let mut found = BTreeSet::new();
        for id in held.values() {
            let claims = store.claims(id).await.unwrap();
            if claims
                .iter()
                .any(|c| c.outcome.as_deref() == Some("expired"))
            {
                assert!(claims.len() >= 2, "{claims:?}");
                found.insert(id.clone());
            }
        }
        found
    };
    assert_eq!(expired.len(), 1, "one job lost its worker: {held:?}");
}
