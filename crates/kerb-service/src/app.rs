//! The application: binds, wires store, scheduler and router together, and shuts down
//! gracefully (stop accepting, end SSE streams, stop running jobs and send them back to the
//! queue, to resume from their last episode boundary).

use super::artifacts::Artifacts;
use super::config::{ServiceConfig, WorkerConfig};
use super::http::{AppState, ops_router, router};
use super::metrics::ServiceMetrics;
use super::scheduler::{CoreRunner, JobRunner, Scheduler, SchedulerConfig};
use super::serve::{ConnectionLimits, serve};
use super::store::{Store, redacted};
use anyhow::Context;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

/// What a process serves besides running jobs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// The HTTP API (`kerb serve`), with local workers unless it has none.
    Api,
    /// A worker (`kerb worker`): jobs, and the probes and metrics alone.
    Worker,
}

/// A bound, ready-to-run service.
pub struct Application {
    listener: TcpListener,
    address: SocketAddr,
    limits: ConnectionLimits,
    state: AppState,
    role: Role,
    signals: StopSignals,
}

impl Application {
    /// Opens the store, applies migrations and binds, running jobs with kerb's RL core.
    pub async fn build(config: ServiceConfig) -> anyhow::Result<Application> {
        Self::build_with_runner(config, Arc::new(CoreRunner)).await
    }

    /// A worker: opens the store and binds its health endpoint, running jobs with kerb's RL
    /// core.
    pub async fn build_worker(config: WorkerConfig) -> anyhow::Result<Application> {
        let service = ServiceConfig::for_worker(config);
        Self::build_as(Role::Worker, service, Arc::new(CoreRunner)).await
    }

    /// As [`Application::build`], with another job runner.
    pub async fn build_with_runner(
        config: ServiceConfig,
        runner: Arc<dyn JobRunner>,
    ) -> anyhow::Result<Application> {
        Self::build_as(Role::Api, config, runner).await
    }

    /// A process of either role.
    pub async fn build_as(
        role: Role,
        config: ServiceConfig,
        runner: Arc<dyn JobRunner>,
    ) -> anyhow::Result<Application> {
        let runner_config = &config.runner;
        let data_dir = &runner_config.data_dir;
        std::fs::create_dir_all(data_dir).with_context(|| {
            format!("Failed to create the data directory {}", data_dir.display())
        })?;
        let url = runner_config.database_url();
        let store = Store::connect(&url)
            .await
            .with_context(|| format!("Failed to open the database {}", redacted(&url)))?;
        let artifacts_url = runner_config.artifacts_url();
        let artifacts = Artifacts::open(&artifacts_url)
            .with_context(|| format!("Failed to open the artifact store {artifacts_url}"))?
            .with_patience(runner_config.artifact_patience());
        artifacts
            .check()
            .await
            .with_context(|| format!("The artifact store {artifacts_url} cannot be used"))?;
        let scheduler = Scheduler::new(
            store.clone(),
            runner,
            SchedulerConfig {
                workers: runner_config.workers,
                job_threads: runner_config.threads_per_job(),
                lease: runner_config.lease(),
                tick: runner_config.tick(),
                data_dir: data_dir.clone(),
                artifacts: artifacts.clone(),
            },
        );
        let listener = TcpListener::bind(&config.bind)
            .await
            .with_context(|| format!("Failed to bind {}", config.bind))?;
        let address = listener
            .local_addr()
            .context("Failed to read the bound address")?;
        let state = AppState {
            store,
            scheduler,
            data_dir: Arc::new(config.runner.data_dir.clone()),
            artifacts,
            token: config
                .token
                .as_deref()
                .filter(|t| !t.is_empty())
                .map(Arc::from),
            metrics: Arc::new(ServiceMetrics::default()),
            shutdown: CancellationToken::new(),
            request_timeout: Duration::from_secs(config.request_timeout_secs.max(1)),
        };
        let limits = ConnectionLimits {
            header_timeout: config.header_timeout(),
            max_connections: config.max_connections,
        };
        Ok(Application {
            listener,
            address,
            limits,
            state,
            role,
            // Listened for from here on: a SIGTERM that comes before `run_until_stopped` (a
            // container stopped as it starts) drains it too, instead of killing it.
            signals: StopSignals::listen(),
        })
    }

    /// The bound port.
    pub fn port(&self) -> u16 {
        self.address.port()
    }

    /// The bound address.
    pub fn address(&self) -> SocketAddr {
        self.address
    }

    /// Cancelling this token shuts the service down as a signal would.
    pub fn shutdown_token(&self) -> CancellationToken {
        self.state.shutdown.clone()
    }

    /// This process's scheduler.
    pub fn scheduler(&self) -> Arc<Scheduler> {
        Arc::clone(&self.state.scheduler)
    }

    /// Serves until Ctrl-C, SIGTERM or the shutdown token, then drains.
    pub async fn run_until_stopped(self) -> anyhow::Result<()> {
        let shutdown = self.state.shutdown.clone();
        tokio::spawn(cancel_on_signal(self.signals, shutdown.clone()));
        let scheduler = tokio::spawn(Arc::clone(&self.state.scheduler).run(shutdown.clone()));
        let store = self.state.store.clone();
        let app = match self.role {
            Role::Api => {
                // Experiments go on without a client watching (only the API creates jobs).
                tokio::spawn(crate::http::experiments::keep_advancing(
                    self.state.clone(),
                    shutdown.clone(),
                ));
                router(self.state)
            }
            Role::Worker => ops_router(self.state),
        };
        tracing::info!(address = %self.address, role = ?self.role, "kerb listening");
        serve(self.listener, app, self.limits, shutdown.clone()).await;
        shutdown.cancel();
        scheduler.await.context("Scheduler task failed")?;
        store.close().await;
        tracing::info!("kerb service stopped");
        Ok(())
    }
}

/// SIGINT (Ctrl-C) and SIGTERM, caught from the moment this is made (the OS's default action,
/// to end the process at once, no longer applies).
struct StopSignals {
    #[cfg(unix)]
    interrupt: Option<tokio::signal::unix::Signal>,
    #[cfg(unix)]
    terminate: Option<tokio::signal::unix::Signal>,
}

impl StopSignals {
    /// Starts listening (inside the runtime); a signal that cannot be listened for is waited
    /// for never.
    fn listen() -> StopSignals {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            StopSignals {
                interrupt: signal(SignalKind::interrupt()).ok(),
                terminate: signal(SignalKind::terminate()).ok(),
            }
        }
        #[cfg(not(unix))]
        StopSignals {}
    }
}

async fn cancel_on_signal(signals: StopSignals, shutdown: CancellationToken) {
    #[cfg(unix)]
    let (ctrl_c, terminate) = {
        let wait = |signal: Option<tokio::signal::unix::Signal>| async move {
            match signal {
                Some(mut signal) => {
                    signal.recv().await;
                }
                None => std::future::pending::<()>().await,
            }
        };
        (wait(signals.interrupt), wait(signals.terminate))
    };
    #[cfg(not(unix))]
    let (ctrl_c, terminate) = {
        let _ = signals;
        let ctrl_c = async {
            if tokio::signal::ctrl_c().await.is_err() {
                std::future::pending::<()>().await;
            }
        };
        (ctrl_c, std::future::pending::<()>())
    };
    tokio::select! {
        _ = ctrl_c => tracing::info!("Ctrl-C: shutting down"),
        _ = terminate => tracing::info!("SIGTERM: shutting down"),
        _ = shutdown.cancelled() => {}
    }
    shutdown.cancel();
}
