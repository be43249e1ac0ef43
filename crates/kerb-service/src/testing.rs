//! Scratch databases for tests (feature `testing`, and this crate's own unit tests): a fresh
//! SQLite file, or a fresh database on a real PostgreSQL server, dropped afterwards.
//!
//! The PostgreSQL server is `KERB_TEST_POSTGRES_URL`, else `postgres://postgres@127.0.0.1:5432/test`
//! (any database of it the test user may connect to; scratch databases are created beside it).
//! When none answers, tests that need one are skipped with a line on stderr saying so, unless
//! `KERB_REQUIRE_SERVICES` is set (as `.ci/run` sets it): then they fail, with the cause.

use crate::store::{Store, redacted};
use sqlx::Connection;
use std::io::Write;
use std::process::Command;
use std::time::Duration;

/// The server tried when `KERB_TEST_POSTGRES_URL` is not set.
pub const DEFAULT_POSTGRES_URL: &str = "postgres://postgres@127.0.0.1:5432/test";

/// Whether missing servers fail tests instead of skipping them.
pub fn services_required() -> bool {
    std::env::var_os("KERB_REQUIRE_SERVICES").is_some_and(|v| !v.is_empty() && v != "0")
}

/// Says, on the real stderr (past the test harness's capture), that a test was skipped.
pub fn report_skip(test: &str, why: &str) {
    let _ = writeln!(
        std::io::stderr(),
        "SKIPPED {test}: {why} (set KERB_REQUIRE_SERVICES=1 to fail instead)"
    );
}

/// What a test needs, if it is there: `None` (said on stderr) when it is missing, a panic
/// with the reason when services are required.
pub fn needed<T>(test: &str, found: Result<T, String>) -> Option<T> {
    match found {
        Ok(service) => Some(service),
        Err(why) if services_required() => {
            panic!("{test}: {why}, and KERB_REQUIRE_SERVICES is set")
        }
        Err(why) => {
            report_skip(test, &why);
            None
        }
    }
}

/// The address a `kerb` child process prints on its first stdout line (`kerb listening on
/// http://…`), read from its piped stdout.
pub fn listening_address(child: &mut std::process::Child) -> String {
    use std::io::BufRead;
    let stdout = child.stdout.take().expect("the child's stdout is piped");
    let mut line = String::new();
    std::io::BufReader::new(stdout)
        .read_line(&mut line)
        .expect("kerb prints its address");
    assert!(line.starts_with("kerb listening on "), "{line:?}");
    line.trim()
        .rsplit(' ')
        .next()
        .unwrap_or_default()
        .to_string()
}

/// The PostgreSQL server for tests, if one answers. Panics when none does and services are
/// required.
pub async fn postgres_server(test: &str) -> Option<String> {
    sqlx::any::install_default_drivers();
    let url =
        std::env::var("KERB_TEST_POSTGRES_URL").unwrap_or_else(|_| DEFAULT_POSTGRES_URL.into());
    let attempt =
        tokio::time::timeout(Duration::from_secs(5), sqlx::AnyConnection::connect(&url)).await;
    let cause = match attempt {
        Ok(Ok(connection)) => {
            let _ = connection.close().await;
            return Some(url);
        }
        Ok(Err(e)) => e.to_string(),
        Err(_) => "no answer within 5 s".to_string(),
    };
    needed(
        test,
        Err(format!("no PostgreSQL at {} ({cause})", redacted(&url))),
    )
}

/// A database of its own on the test server, dropped (with any connections left) on drop.
pub struct ScratchPostgres {
    server: String,
    name: String,
    /// URL of the scratch database.
    pub url: String,
}

impl ScratchPostgres {
    /// Creates a fresh, empty database on `server`.
    pub async fn create(server: &str) -> ScratchPostgres {
        let name = format!("kerb_test_{}", uuid::Uuid::new_v4().simple());
        let mut admin = sqlx::AnyConnection::connect(server)
            .await
            .expect("connect to the test PostgreSQL");
        sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
            .execute(&mut admin)
            .await
            .expect("create a scratch database");
        let _ = admin.close().await;
        let mut url = url::Url::parse(server).expect("a PostgreSQL URL");
        url.set_path(&name);
        ScratchPostgres {
            server: server.to_string(),
            url: url.to_string(),
            name,
        }
    }
}

impl Drop for ScratchPostgres {
    fn drop(&mut self) {
        let (server, name) = (self.server.clone(), self.name.clone());
        // Drop may run inside a runtime, which cannot block on another; a thread of its own can.
        let dropped = std::thread::spawn(move || {
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .ok()?;
            runtime.block_on(async {
                let mut admin = sqlx::AnyConnection::connect(&server).await.ok()?;
                let statement = format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)");
                let done = sqlx::query(sqlx::AssertSqlSafe(statement))
                    .execute(&mut admin)
                    .await;
                let _ = admin.close().await;
                done.ok()
            })
        });
        let _ = dropped.join();
    }
}

/// Where a scratch store lives; keeps it alive while held.
pub enum Scratch {
    /// A SQLite file in a temporary directory.
    Sqlite(tempfile::TempDir),
    /// A PostgreSQL database.
    Postgres(ScratchPostgres),
}

impl Scratch {
    /// A fresh SQLite database's URL and its directory.
    pub fn sqlite() -> (Scratch, String) {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let url = format!("sqlite://{}", dir.path().join("kerb.db").display());
        (Scratch::Sqlite(dir), url)
    }

    /// A fresh PostgreSQL database's URL, when a server answers (see the module doc).
    pub async fn postgres(test: &str) -> Option<(Scratch, String)> {
        let server = postgres_server(test).await?;
        let db = ScratchPostgres::create(&server).await;
        let url = db.url.clone();
        Some((Scratch::Postgres(db), url))
    }

    /// A fresh database on every backend available: SQLite always, PostgreSQL when a
    /// server answers.
    pub async fn every_backend(test: &str) -> Vec<(Scratch, String)> {
        let mut all = vec![Scratch::sqlite()];
        all.extend(Scratch::postgres(test).await);
        all
    }
}

/// Opens a store on each backend available (see [`Scratch::every_backend`]).
pub async fn stores(test: &str) -> Vec<(Scratch, Store)> {
    let mut opened = Vec::new();
    for (scratch, url) in Scratch::every_backend(test).await {
        let store = Store::connect(&url).await.expect("open a scratch store");
        opened.push((scratch, store));
    }
    opened
}

/// A PostgreSQL server of a test's own (`initdb` and `pg_ctl` from the installed server, on a
/// free port, trust auth, its files in a temporary directory), which the test may stop and
/// start again: a database outage without touching the machine's server. Stopped on drop.
pub struct ThrowawayPostgres {
    bin: std::path::PathBuf,
    dir: tempfile::TempDir,
    port: u16,
    /// URL of its `postgres` database.
    pub url: String,
}

impl ThrowawayPostgres {
    /// Initialises and starts one; `None` (said on stderr) when the server's programs are
    /// not installed, or they cannot run here. Panics instead when services are required.
    pub fn start(test: &str) -> Option<ThrowawayPostgres> {
        needed(test, Self::try_start())
    }

    fn try_start() -> Result<ThrowawayPostgres, String> {
        let bin = std::fs::read_dir("/usr/lib/postgresql")
            .map_err(|_| "PostgreSQL's programs are not installed (/usr/lib/postgresql)")?
            .filter_map(|e| e.ok().map(|e| e.path().join("bin")))
            .filter(|bin| bin.join("initdb").exists())
            .max()
            .ok_or("no initdb under /usr/lib/postgresql")?;
        let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map_err(|e| e.to_string())?
            .port();
        let server = ThrowawayPostgres {
            url: format!("postgres://postgres@127.0.0.1:{port}/postgres"),
            bin,
            dir,
            port,
        };
        // PostgreSQL refuses to run as root: then it runs as the `postgres` user.
        if is_root() {
            let owned = Command::new("chown")
                .args(["-R", "postgres"])
                .arg(server.dir.path())
                .status()
                .map_err(|e| e.to_string())?;
            if !owned.success() {
                return Err("cannot hand the data directory to the postgres user".into());
            }
        }
        let data = server.data_dir();
        server.run(
            "initdb",
            &["-D", &data, "-A", "trust", "-U", "postgres", "--no-sync"],
        )?;
        server.start_again()?;
        Ok(server)
    }

    fn data_dir(&self) -> String {
        self.dir.path().join("data").display().to_string()
    }

    fn run(&self, program: &str, args: &[&str]) -> Result<(), String> {
        let path = self.bin.join(program);
        let mut command = if is_root() {
            let mut c = Command::new("runuser");
            c.args(["-u", "postgres", "--"]).arg(&path);
            c
        } else {
            Command::new(&path)
        };
        let output = command
            .args(args)
            .output()
            .map_err(|e| format!("{program}: {e}"))?;
        if output.status.success() {
            Ok(())
        } else {
            Err(format!(
                "{program} failed: {}",
                String::from_utf8_lossy(&output.stderr).trim()
            ))
        }
    }

    /// Starts the server (again), waiting until it accepts connections.
    pub fn start_again(&self) -> Result<(), String> {
        let options = format!(
            "-p {} -k {} -c listen_addresses=127.0.0.1 -c fsync=off",
            self.port,
            self.dir.path().display()
        );
        let log = self.dir.path().join("server.log").display().to_string();
        self.run(
            "pg_ctl",
            &[
                "-D",
                &self.data_dir(),
                "-o",
                &options,
                "-l",
                &log,
                "-w",
                "start",
            ],
        )
    }

    /// Stops the server at once (connections are cut), as a crash or a restart would.
    pub fn stop(&self) -> Result<(), String> {
        self.run(
            "pg_ctl",
            &["-D", &self.data_dir(), "-m", "immediate", "-w", "stop"],
        )
    }
}

impl Drop for ThrowawayPostgres {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

fn is_root() -> bool {
    // SAFETY: geteuid(2) cannot fail and touches no memory.
    unsafe { libc::geteuid() == 0 }
}

/// Debian's libfaketime (package `faketime`; `.ci/run` installs it), for running a process
/// with its wall clock moved: preloaded into the process, it shifts what the C library's
/// clock functions answer for `CLOCK_REALTIME`, while the monotonic clock (timers, tokio) is
/// left alone, as on a machine whose clock is simply set wrong.
pub struct FakeTime {
    library: std::path::PathBuf,
}

impl FakeTime {
    /// Finds the library; `None` (said on stderr) when it is not installed, unless services
    /// are required.
    pub fn find(test: &str) -> Option<FakeTime> {
        needed(test, Self::try_find())
    }

    fn try_find() -> Result<FakeTime, String> {
        // Debian installs it under the architecture's library directory.
        std::fs::read_dir("/usr/lib")
            .map_err(|e| e.to_string())?
            .filter_map(|e| e.ok())
            .map(|e| e.path().join("faketime/libfaketime.so.1"))
            .find(|library| library.exists())
            .map(|library| FakeTime { library })
            .ok_or_else(|| {
                "no libfaketime (/usr/lib/<arch>/faketime/libfaketime.so.1; Debian package \
                 `faketime`)"
                    .to_string()
            })
    }

    /// The environment that starts a process with its wall clock `seconds` ahead (behind
    /// when negative).
    pub fn env(&self, seconds: i64) -> Vec<(&'static str, String)> {
        vec![
            ("LD_PRELOAD", self.library.display().to_string()),
            ("FAKETIME", format!("{seconds:+}")),
            ("FAKETIME_DONT_FAKE_MONOTONIC", "1".into()),
        ]
    }
}

/// A real S3-compatible server on loopback for a test: moto's `moto_server` (PyPI
/// `moto[server]`), from `KERB_TEST_MOTO_SERVER` (its path; `.ci/run` installs it into
/// `target/moto-venv`) or `PATH`, on a free port, with a bucket `kerb` made. Killed on drop.
pub struct S3Server {
    child: std::process::Child,
    /// `http://127.0.0.1:<port>`.
    pub endpoint: String,
}

/// The bucket every test server has.
pub const TEST_BUCKET: &str = "kerb";

impl S3Server {
    /// Starts one; `None` (said on stderr) when moto is not installed, unless services are
    /// required.
    pub fn start(test: &str) -> Option<S3Server> {
        needed(test, Self::try_start(false))
    }

    /// As [`S3Server::start`], checking credentials: it knows none, so every request after
    /// the bucket is made is refused (403), as wrong credentials are.
    pub fn start_refusing_credentials(test: &str) -> Option<S3Server> {
        needed(test, Self::try_start(true))
    }

    fn try_start(authenticate: bool) -> Result<S3Server, String> {
        let program =
            std::env::var("KERB_TEST_MOTO_SERVER").unwrap_or_else(|_| "moto_server".into());
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map_err(|e| e.to_string())?
            .port();
        let mut command = Command::new(&program);
        if authenticate {
            // moto's switch for checking credentials, after this many requests (the bucket's).
            command.env("INITIAL_NO_AUTH_ACTION_COUNT", "1");
        }
        let child = command
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .map_err(|e| format!("no S3 test server (`{program}`, from PyPI moto[server]): {e}"))?;
        let server = S3Server {
            child,
            endpoint: format!("http://127.0.0.1:{port}"),
        };
        let address = format!("127.0.0.1:{port}");
        let deadline = std::time::Instant::now() + Duration::from_secs(30);
        loop {
            match http_status(&address, "PUT", &format!("/{TEST_BUCKET}")) {
                Ok(200) => return Ok(server),
                Ok(status) => return Err(format!("{program} refused a bucket: HTTP {status}")),
                Err(_) if std::time::Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(100));
                }
                Err(e) => return Err(format!("{program} did not answer: {e}")),
            }
        }
    }

    /// The environment a `kerb` process needs to use this server (the usual AWS variables).
    pub fn env(&self) -> Vec<(&'static str, String)> {
        vec![
            ("AWS_ACCESS_KEY_ID", "kerb-test".into()),
            ("AWS_SECRET_ACCESS_KEY", "kerb-test-secret".into()),
            ("AWS_REGION", "us-east-1".into()),
            ("AWS_ENDPOINT_URL", self.endpoint.clone()),
            ("AWS_ALLOW_HTTP", "true".into()),
        ]
    }

    /// An artifact-store URL under a prefix of its own.
    pub fn url(&self, prefix: &str) -> String {
        format!("s3://{TEST_BUCKET}/{prefix}")
    }
}

impl Drop for S3Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One bodiless HTTP/1.1 request's status code, over a plain socket.
fn http_status(address: &str, method: &str, path: &str) -> std::io::Result<u16> {
    use std::io::Read;
    let mut socket = std::net::TcpStream::connect(address)?;
    socket.set_read_timeout(Some(Duration::from_secs(5)))?;
    write!(
        socket,
        "{method} {path} HTTP/1.1\r\nHost: {address}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    )?;
    let mut head = [0u8; 12];
    socket.read_exact(&mut head)?;
    String::from_utf8_lossy(&head[9..12])
        .parse()
        .map_err(|_| std::io::Error::other("not an HTTP answer"))
}

/// Where a [`GatedRunner`] holds a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Hold {
    /// Before every run starts.
    AtStart,
    /// Before reporting training episode `n`, the first time any run reaches it (a resumed
    /// run that starts past it is not held again).
    AtEpisode(u64),
}

/// kerb's real training and evaluation loops ([`CoreRunner`]), held at a gate: a held run
/// says so (with its job's id) and waits until the test opens the gate for it. A test so
/// knows that a job is running at a known point, acts (a tick, a cancel, a stolen lease), and
/// only then lets it go on: exact under any load, with no sleeps.
///
/// [`CoreRunner`]: crate::CoreRunner
pub struct GatedRunner {
    hold: Hold,
    reached: tokio::sync::mpsc::UnboundedSender<String>,
    gate: std::sync::Mutex<std::sync::mpsc::Receiver<()>>,
    held_episode: std::sync::atomic::AtomicBool,
}

/// The test's side of a [`GatedRunner`].
pub struct Gate {
    reached: tokio::sync::mpsc::UnboundedReceiver<String>,
    open: std::sync::mpsc::Sender<()>,
}

/// How long a [`Gate`] waits for a run before calling the test stuck.
const GATE_PATIENCE: Duration = Duration::from_secs(120);

impl GatedRunner {
    /// A runner holding runs at `hold`, and the gate that releases them.
    pub fn new(hold: Hold) -> (std::sync::Arc<GatedRunner>, Gate) {
        let (reached, reached_rx) = tokio::sync::mpsc::unbounded_channel();
        let (open, gate) = std::sync::mpsc::channel();
        let runner = GatedRunner {
            hold,
            reached,
            gate: std::sync::Mutex::new(gate),
            held_episode: std::sync::atomic::AtomicBool::new(false),
        };
        let gate = Gate {
            reached: reached_rx,
            open,
        };
        (std::sync::Arc::new(runner), gate)
    }

    /// Says that job `job_id`'s run is held, then blocks its thread until the gate opens. A
    /// test that dropped its [`Gate`] lets every run through.
    fn wait_at_gate(&self, job_id: String) {
        let _ = self.reached.send(job_id);
        let gate = (self.gate.lock()).expect("the gate's lock is poisoned: a held run panicked");
        let _ = gate.recv();
    }

    /// Whether `event` is the episode this runner holds, the first time it comes.
    fn holds(&self, event: &kerb_agent::run::RunEvent) -> bool {
        let Hold::AtEpisode(n) = self.hold else {
            return false;
        };
        matches!(event, kerb_agent::run::RunEvent::Episode(e) if e.episode == n)
            && !self
                .held_episode
                .swap(true, std::sync::atomic::Ordering::SeqCst)
    }
}

/// The job id a run's working directory (`<data-dir>/jobs/<id>`, see
/// [`crate::scheduler::job_dir`]) is named by.
fn job_of(dir: &std::path::Path) -> String {
    dir.file_name()
        .map(|name| name.to_string_lossy().into_owned())
        .unwrap_or_default()
}

impl crate::JobRunner for GatedRunner {
    fn train(
        &self,
        request: &kerb_agent::run::TrainRequest,
        observer: &mut dyn kerb_agent::run::RunObserver,
        cancel: &kerb_agent::run::CancelToken,
    ) -> anyhow::Result<kerb_agent::run::TrainOutcome> {
        let job_id = job_of(&request.out_dir);
        if self.hold == Hold::AtStart {
            self.wait_at_gate(job_id.clone());
        }
        let mut gated = |event: &kerb_agent::run::RunEvent| {
            if self.holds(event) {
                self.wait_at_gate(job_id.clone());
            }
            observer.on_event(event)
        };
        kerb_agent::run::train(request, &mut gated, cancel)
    }

    fn evaluate(
        &self,
        request: &kerb_agent::run::EvalRequest,
        observer: &mut dyn kerb_agent::run::RunObserver,
        cancel: &kerb_agent::run::CancelToken,
    ) -> anyhow::Result<kerb_agent::run::EvalOutcome> {
        if self.hold == Hold::AtStart {
            let dir = request.checkpoint.parent().unwrap_or(&request.checkpoint);
            self.wait_at_gate(job_of(dir));
        }
        kerb_agent::run::evaluate(request, observer, cancel)
    }
}

impl Gate {
    /// Waits until a run is held; returns its job's id. Panics when none is within
    /// [`GATE_PATIENCE`] (the test is stuck, or the job never ran).
    pub async fn reached(&mut self) -> String {
        match tokio::time::timeout(GATE_PATIENCE, self.reached.recv()).await {
            Ok(Some(job_id)) => job_id,
            Ok(None) => panic!("the gated runner is gone"),
            Err(_) => panic!("no run reached the gate within {GATE_PATIENCE:?}"),
        }
    }

    /// Lets one held run (or the next to arrive) go on.
    pub fn open(&self) {
        // Every runner holding the other end is gone: nothing is held.
        let _ = self.open.send(());
    }
}
