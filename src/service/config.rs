//! Service configuration: flags and environment variables.

/// How the service runs.
#[derive(Debug, Clone, clap::Args)]
pub struct ServiceConfig {
    /// Address to listen on.
    #[arg(long, env = "KERB_BIND", default_value = "127.0.0.1:8080")]
    pub bind: String,
}

impl ServiceConfig {
    /// The configuration when no subcommand was given: environment variables, else defaults.
    pub fn from_env_and_defaults() -> Self {
        todo!()
    }
}
