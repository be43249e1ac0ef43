//! The training service: HTTP API (axum), job scheduler with leases, SQLite or PostgreSQL
//! store (sqlx), and the learning-curve plots it serves (drawn by `kerb-plot`).
//!
//! Run it with `cargo run --release` (or `kerb serve --help` for the settings), then:
//!
//! ```text
//! curl -X POST localhost:8080/v1/jobs -H 'content-type: application/json' \
//!      -d '{"kind": "train", "preset": "seed", "episodes": 50}'
//! curl localhost:8080/v1/jobs/<id>
//! curl -N localhost:8080/v1/jobs/<id>/events
//! ```
//!
//! This is the only crate that uses tokio, axum or sqlx; it drives training and evaluation
//! only through [`kerb_agent::run`].

pub mod app;
pub mod artifacts;
pub mod config;
pub mod events;
pub mod http;
pub mod jobs;
pub mod metrics;
pub mod run_files;
pub mod scheduler;
pub mod serve;
pub mod store;
#[cfg(any(test, feature = "testing"))]
pub mod testing;

pub use app::{Application, Role};
pub use events::JobEvent;
pub use http::{AppState, router};
pub use scheduler::{CoreRunner, JobRunner, Scheduler};

use anyhow::Context;

/// Starts the service and blocks until it shuts down.
pub fn serve(config: config::ServiceConfig) -> anyhow::Result<()> {
    run_application(Application::build(config))
}

/// Starts a worker (jobs, and a health endpoint) and blocks until it shuts down.
pub fn work(config: config::WorkerConfig) -> anyhow::Result<()> {
    run_application(Application::build_worker(config))
}

fn run_application(
    build: impl std::future::Future<Output = anyhow::Result<Application>>,
) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("Failed to start the async runtime")?;
    runtime.block_on(async {
        let app = build.await?;
        // One stable line on stdout, so scripts (and tests) can find a port-0 server.
        println!("kerb listening on http://{}", app.address());
        app.run_until_stopped().await
    })
}
