//! The `kerb` binary: apply the process-wide defaults, parse the command line, set up logging,
//! dispatch.

mod cli;

use anyhow::Context;
use clap::Parser;
use std::io::IsTerminal;

/// The filter used when `RUST_LOG` is not set.
const DEFAULT_FILTER: &str = "info,tower_http=info,sqlx=warn";

fn main() -> anyhow::Result<()> {
    // SAFETY: nothing has started a thread yet.
    unsafe { kerb_agent::process::set_process_defaults() };
    init_logging()?;
    cli::run(cli::Cli::parse())
}

/// How log lines are written to stderr, from `KERB_LOG_FORMAT`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum LogFormat {
    /// One human-readable line per event (the default); coloured only on a terminal.
    Text,
    /// One JSON object per line, for log collectors: `timestamp`, `level`, `target`, the
    /// event's fields (`message` among them) at the top level, and the span it happened in.
    Json,
}

impl LogFormat {
    /// Parses `KERB_LOG_FORMAT` (unset or empty means text).
    fn from_env() -> anyhow::Result<LogFormat> {
        match std::env::var("KERB_LOG_FORMAT").as_deref() {
            Err(_) | Ok("") | Ok("text") => Ok(LogFormat::Text),
            Ok("json") => Ok(LogFormat::Json),
            Ok(other) => anyhow::bail!("KERB_LOG_FORMAT={other:?}: expected `text` or `json`"),
        }
    }
}

/// Logs to stderr, filtered by `RUST_LOG`, in the format `KERB_LOG_FORMAT` names. ANSI colour
/// codes only when stderr is a terminal and `NO_COLOR` is unset: a container's or a service
/// manager's log collector stores what it reads, escape codes and all.
fn init_logging() -> anyhow::Result<()> {
    let format = LogFormat::from_env().context("Failed to set up logging")?;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| DEFAULT_FILTER.into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => {
            let colour = std::io::stderr().is_terminal()
                && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty());
            builder.with_ansi(colour).init();
        }
        LogFormat::Json => builder
            .json()
            .flatten_event(true)
            .with_current_span(true)
            .with_span_list(false)
            .init(),
    }
    Ok(())
}
