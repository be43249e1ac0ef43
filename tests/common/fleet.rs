//! A fleet whose network the test controls, for `tests/faults.rs` and `tests/chaos.rs`: a
//! private PostgreSQL and a moto S3 server on loopback, each reached by the workers through a
//! [`Relay`] on [`SERVICES`]; an API-only `kerb serve` in the test's namespace (its own
//! connections direct, as a healthy machine's); `kerb worker`s, each in a namespace of its own
//! behind a [`Link`] when the test wants faults between it and the services, each with a data
//! directory of its own as if on a machine of its own. Also what every fault test checks: each
//! job succeeded, each episode stored once, and the rows equal those of the same run with no
//! fault (`kerb train` on this machine, training being deterministic).

use crate::csv_rows::rows_without_wall_time;
use crate::netlab::{Link, SERVICES};
use crate::relay::Relay;
use kerb_service::testing::{S3Server, ThrowawayPostgres, listening_address};
use serde_json::Value;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};

/// The services of a fleet: the database and the S3 server, and the relays namespaced
/// workers reach them through.
pub(crate) struct Services {
    /// The private PostgreSQL server (stopped and started again by the restart case).
    pub database: ThrowawayPostgres,
    s3: S3Server,
    relays: Option<Relays>,
}

/// The services' addresses for namespaced workers.
pub(crate) struct Relays {
    /// The database's.
    pub database: Relay,
    /// The S3 server's (stopped for the S3 outage).
    pub s3: Relay,
}

impl Services {
    /// Starts them, on loopback only; `None` (said on stderr) when PostgreSQL or moto is
    /// missing, unless services are required.
    pub(crate) fn start(test: &str) -> Option<Services> {
        Some(Services {
            database: ThrowawayPostgres::start(test)?,
            s3: S3Server::start(test)?,
            relays: None,
        })
    }

    /// As [`Services::start`], with relays on [`SERVICES`] for workers behind links (make the
    /// links first: the address exists only while a link has it).
    pub(crate) fn start_relayed(test: &str) -> Option<Services> {
        let mut services = Self::start(test)?;
        let relay = |url: &str| {
            let upstream = SocketAddr::from(([127, 0, 0, 1], port_of(url)));
            Relay::start(SERVICES, upstream).unwrap()
        };
        services.relays = Some(Relays {
            database: relay(&services.database.url),
            s3: relay(&services.s3.endpoint),
        });
        Some(services)
    }

    /// The relays (panics for services started without).
    pub(crate) fn relays(&self) -> &Relays {
        self.relays.as_ref().expect("services started with relays")
    }

    /// The database URL: direct on loopback, or through the relay.
    pub(crate) fn database_url(&self, relayed: bool) -> String {
        if relayed {
            let address = self.relays().database.address();
            format!("postgres://postgres@{address}/postgres")
        } else {
            self.database.url.clone()
        }
    }

    /// The AWS variables for a process: moto direct, or through the relay.
    pub(crate) fn s3_env(&self, relayed: bool) -> Vec<(&'static str, String)> {
        let mut env = self.s3.env();
        if relayed {
            let endpoint = format!("http://{}", self.relays().s3.address());
            for (key, value) in &mut env {
                if *key == "AWS_ENDPOINT_URL" {
                    value.clone_from(&endpoint);
                }
            }
        }
        env
    }

    /// The artifact store every process of the fleet names.
    pub(crate) fn artifacts_url(&self) -> String {
        self.s3.url("fleet")
    }
}

/// The port of a URL that names one (`scheme://[user@]host:port[/path]`).
fn port_of(url: &str) -> u16 {
    let authority = url.split("://").nth(1).unwrap().split('/').next().unwrap();
    authority.rsplit(':').next().unwrap().parse().unwrap()
}

/// Settings every process of a fleet shares.
#[derive(Clone, Debug)]
pub(crate) struct Settings {
    /// Lease length, seconds.
    pub lease_secs: u64,
    /// Scheduler tick, milliseconds.
    pub tick_ms: u64,
}

/// A `kerb` process of the fleet; killed on drop.
pub(crate) struct Member {
    child: Child,
    /// Where its HTTP endpoint listens (in its namespace, for a worker behind a link).
    pub address: String,
    log: PathBuf,
    _data: tempfile::TempDir,
}

impl Member {
    /// The API: `kerb serve --workers 0`, on loopback, its connections direct.
    pub(crate) fn api(services: &Services, settings: &Settings) -> Member {
        Self::start(
            "serve",
            None,
            &services.database_url(false),
            &services.s3_env(false),
            &services.artifacts_url(),
            settings,
            &["--workers", "0"],
        )
    }

    /// A worker running one job at a time: in `link`'s namespace, through the relays, when
    /// given; else beside the test, direct.
    pub(crate) fn worker(services: &Services, link: Option<&Link>, settings: &Settings) -> Member {
        Self::start(
            "worker",
            link,
            &services.database_url(link.is_some()),
            &services.s3_env(link.is_some()),
            &services.artifacts_url(),
            settings,
            &["--workers", "1"],
        )
    }

    /// Starts `kerb <role>` with its own data directory, logging to a file there, and waits
    /// for its listening line.
    fn start(
        role: &str,
        link: Option<&Link>,
        database_url: &str,
        env: &[(&'static str, String)],
        artifacts: &str,
        settings: &Settings,
        extra: &[&str],
    ) -> Member {
        let data = tempfile::tempdir().unwrap();
        let log = data.path().join("stderr.log");
        let mut command = Command::new(env!("CARGO_BIN_EXE_kerb"));
        command
            .arg(role)
            .args(["--bind", "127.0.0.1:0"])
            .args(["--tick-ms", &settings.tick_ms.to_string()])
            .args(["--lease-secs", &settings.lease_secs.to_string()])
            .args(["--database-url", database_url, "--artifacts", artifacts])
            .arg("--data-dir")
            .arg(data.path())
            .args(extra)
            .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
            .env_remove("KERB_TOKEN")
            .env_remove("RUST_LOG")
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).unwrap());
        if let Some(link) = link {
            link.enter(&mut command);
        }
        let mut child = command.spawn().expect("kerb starts");
        let address = listening_address(&mut child);
        Member {
            child,
            address,
            log,
            _data: data,
        }
    }

    /// Its process id.
    pub(crate) fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends it `signal`.
    pub(crate) fn signal(&self, signal: libc::c_int) {
        // SAFETY: kill(2) on our own child, which keeps its pid until we wait for it.
        assert_eq!(unsafe { libc::kill(self.pid() as libc::pid_t, signal) }, 0);
    }

    /// What it has logged so far.
    pub(crate) fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Whether it has exited (and how), without waiting.
    pub(crate) fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child.try_wait().unwrap()
    }
}

impl Drop for Member {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The worker process a lease owner name belongs to (`worker-<pid>-<id>`).
pub(crate) fn owner_pid(owner: &str) -> u32 {
    owner
        .split('-')
        .nth(1)
        .and_then(|p| p.parse().ok())
        .expect("worker-<pid>-<id>")
}

/// The episode rows the API serves for job `id`, as CSV fields without the wall time.
pub(crate) async fn served_rows(client: &reqwest::Client, api: &str, id: &str) -> Vec<Vec<String>> {
    let body = client
        .get(format!("{api}/v1/jobs/{id}/episodes?format=csv"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let file = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(file.path(), body).unwrap();
    rows_without_wall_time(file.path())
}

/// The episode rows of training job `job` (as [`tiny_training`] makes them) run with no
/// fault at all: `kerb train` on this machine, as CSV fields without the wall time.
pub(crate) async fn reference_rows(job: &Value) -> Vec<Vec<String>> {
    let job = job.clone();
    tokio::task::spawn_blocking(move || {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let mut command = Command::new(env!("CARGO_BIN_EXE_kerb"));
        command
            .args(["train", "--quiet", "--threads", "1"])
            .args(["--preset", job["preset"].as_str().unwrap()])
            .args(["--seed", &job["seed"].to_string()])
            .args(["--episodes", &job["episodes"].to_string()])
            .arg("--out")
            .arg(&out)
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        for (key, value) in job["hyperparameters"].as_object().unwrap() {
            command.args(["--set", &format!("{key}={value}")]);
        }
        assert!(command.status().unwrap().success(), "kerb train {job}");
        rows_without_wall_time(&out.join("episodes.csv"))
    })
    .await
    .unwrap()
}

/// Asserts that job `id`'s stored rows equal `reference` row for row.
pub(crate) async fn assert_rows_equal(
    client: &reqwest::Client,
    api: &str,
    id: &str,
    reference: &[Vec<String>],
) {
    let served = served_rows(client, api, id).await;
    assert_eq!(served.len(), reference.len(), "job {id}: rows");
    for (number, (got, want)) in served.iter().zip(reference).enumerate() {
        assert_eq!(
            got, want,
            "job {id}: episode {number} differs from the run with no fault"
        );
    }
}
