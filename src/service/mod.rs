//! The training service: HTTP API, job scheduler with leases, SQLite store.

pub mod config;

/// Starts the service and blocks until it shuts down.
pub fn serve(config: config::ServiceConfig) -> anyhow::Result<()> {
    let _ = config;
    todo!("service")
}
