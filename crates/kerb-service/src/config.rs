//! Service configuration: flags and `KERB_*` environment variables, documented in place so
//! `kerb serve --help` is the reference.

use crate::artifacts::Patience;
use clap::Parser;
use std::path::PathBuf;
use std::time::Duration;

/// Where the state lives and how jobs run: what `kerb serve` and `kerb worker` share.
#[derive(Debug, Clone, clap::Args)]
pub struct RunnerConfig {
    /// Directory for the default database and artifact store, and for the working copies of
    /// the jobs this process runs (`jobs/<id>/`). With a shared database and artifact store,
    /// each process may have its own.
    #[arg(long, env = "KERB_DATA_DIR", default_value = "./kerb-data")]
    pub data_dir: PathBuf,

    /// Database URL: `sqlite://<path>` (default `sqlite://<data-dir>/kerb.db`) or
    /// `postgres://<user>[:<password>]@<host>[:<port>]/<database>`, which several API and
    /// worker processes can share.
    #[arg(long, env = "KERB_DATABASE_URL", hide_env_values = true)]
    pub database_url: Option<String>,

    /// Where jobs' files (checkpoints, replay logs, GIFs) are kept: a directory (default
    /// `<data-dir>/artifacts`) or `s3://<bucket>[/<prefix>]`, whose endpoint and credentials
    /// come from the usual AWS variables (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`,
    /// `AWS_REGION`, `AWS_ENDPOINT_URL` for an S3-compatible server, `AWS_ALLOW_HTTP=true`
    /// for a plain-HTTP one). Every process of one deployment must name the same store.
    #[arg(long, env = "KERB_ARTIFACTS")]
    pub artifacts: Option<String>,

    /// Jobs this process runs at once; 0 runs none (an API-only `kerb serve`). Each job holds
    /// its own replay buffer in memory and uses `--job-threads` threads.
    #[arg(long, env = "KERB_WORKERS", alias = "max-jobs", default_value_t = 1)]
    pub workers: usize,

    /// Threads each job uses for its updates' batch shards and its evaluations (default: the
    /// cores divided among `--workers`, at least 1). Speed only: a job's records and
    /// checkpoints are the same for any number, so a job may move between workers of
    /// different sizes (x86-64 with AVX2, AVX-512 or not: every such CPU computes the same bits;
    /// another architecture has not been compared, docs/CHECKPOINTS.md).
    #[arg(long, env = "KERB_JOB_THREADS", value_parser = clap::value_parser!(u16).range(1..=256))]
    pub job_threads: Option<u16>,

    /// Seconds a job's lease lasts without a heartbeat before another worker may take it over.
    #[arg(long, env = "KERB_LEASE_SECS", default_value_t = 30)]
    pub lease_secs: u64,

    /// Milliseconds between scheduler ticks (claim, heartbeat, reclaim, cancel polling).
    #[arg(long, env = "KERB_TICK_MS", default_value_t = 1000)]
    pub tick_ms: u64,

    /// Seconds an operation on an S3 artifact store (an upload, a download, a listing) keeps
    /// being tried again, waiting 0.1 s doubling to 5 s between tries and logging each, while
    /// the store is out of reach, before it fails (and the job it serves with it). 0 leaves
    /// only the few retries each request makes by itself, for at most 20 s.
    #[arg(long, env = "KERB_ARTIFACT_RETRY_SECS", default_value_t = 300)]
    pub artifact_retry_secs: u64,
}

impl RunnerConfig {
    /// Threads per job: `--job-threads`, else the cores shared among the workers.
    pub fn threads_per_job(&self) -> usize {
        self.job_threads.map_or_else(
            || (kerb_agent::process::available_cores() / self.workers.max(1)).max(1),
            usize::from,
        )
    }
}

/// How the service (`kerb serve`) runs.
#[derive(Debug, Clone, clap::Args)]
pub struct ServiceConfig {
    /// Address to listen on (port 0 picks a free port).
    #[arg(long, env = "KERB_BIND", default_value = "127.0.0.1:8080")]
    pub bind: String,

    /// The store and the local workers.
    #[command(flatten)]
    pub runner: RunnerConfig,

    /// Bearer token required on `/v1/*` when set.
    #[arg(long, env = "KERB_TOKEN", hide_env_values = true)]
    pub token: Option<String>,

    /// Seconds a request may take before it is answered with 408 (SSE streams are exempt).
    #[arg(long, env = "KERB_REQUEST_TIMEOUT_SECS", default_value_t = 30)]
    pub request_timeout_secs: u64,

    /// Seconds a connection may take to send a request's headers, and may sit idle between
    /// requests, before it is closed.
    #[arg(long, env = "KERB_HEADER_TIMEOUT_SECS", default_value_t = 10)]
    pub header_timeout_secs: u64,

    /// Connections open at once; a connection beyond it is closed as soon as it is accepted.
    #[arg(long, env = "KERB_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,
}

/// How a worker (`kerb worker`) runs: no public API, only the probes and metrics.
#[derive(Debug, Clone, clap::Args)]
pub struct WorkerConfig {
    /// Address of the health endpoint (`/healthz`, `/readyz`, `/metrics`; port 0 picks one).
    #[arg(long, env = "KERB_HEALTH_BIND", default_value = "127.0.0.1:8081")]
    pub bind: String,

    /// The store and the jobs this worker runs.
    #[command(flatten)]
    pub runner: RunnerConfig,
}

/// Parses only this config's flags, so defaults and env handling stay in one place.
#[derive(Parser)]
struct Standalone {
    #[command(flatten)]
    config: ServiceConfig,
}

impl RunnerConfig {
    /// The database URL, defaulting to a file in the data directory.
    pub fn database_url(&self) -> String {
        match &self.database_url {
            Some(url) => url.clone(),
            None => format!("sqlite://{}", self.data_dir.join("kerb.db").display()),
        }
    }

    /// The artifact store's URL, defaulting to a directory in the data directory.
    pub fn artifacts_url(&self) -> String {
        match &self.artifacts {
            Some(url) => url.clone(),
            None => self.data_dir.join("artifacts").display().to_string(),
        }
    }

    /// How long a lease lasts.
    pub fn lease(&self) -> Duration {
        Duration::from_secs(self.lease_secs.max(1))
    }

    /// Scheduler tick period.
    pub fn tick(&self) -> Duration {
        Duration::from_millis(self.tick_ms.max(10))
    }

    /// How artifact operations ride out an outage of an S3 store.
    pub fn artifact_patience(&self) -> Patience {
        Patience::for_up_to(Duration::from_secs(self.artifact_retry_secs))
    }
}

impl ServiceConfig {
    /// The configuration when no subcommand was given: environment variables, else defaults.
    pub fn from_env_and_defaults() -> Self {
        Standalone::parse_from(["kerb"]).config
    }

    /// How long a connection may take to send headers, or idle between requests.
    pub fn header_timeout(&self) -> Duration {
        Duration::from_secs(self.header_timeout_secs.max(1))
    }

    /// The settings a worker runs with: its health endpoint served as an API with no `/v1`
    /// routes, no token (nothing there needs one), default connection limits.
    pub fn for_worker(worker: WorkerConfig) -> Self {
        let mut config = Self::from_env_and_defaults();
        config.bind = worker.bind;
        config.runner = worker.runner;
        config.token = None;
        config
    }

    /// A config for `data_dir` with every other setting at its default and a free port.
    pub fn for_data_dir(data_dir: impl Into<PathBuf>) -> Self {
        let mut config = Self::from_env_and_defaults();
        config.bind = "127.0.0.1:0".into();
        config.runner.data_dir = data_dir.into();
        config.runner.database_url = None;
        config.runner.artifacts = None;
        config
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_database_lives_in_the_data_dir() {
        let config = ServiceConfig::for_data_dir("/tmp/x");
        assert_eq!(config.runner.database_url(), "sqlite:///tmp/x/kerb.db");
        assert_eq!(config.bind, "127.0.0.1:0");
    }
}
