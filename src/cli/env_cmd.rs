//! `kerb env tracks` and `kerb env bench`.

use super::{EnvBenchArgs, TracksArgs};

/// Prints the track CSV.
pub fn tracks(args: &TracksArgs) -> anyhow::Result<()> {
    let _ = args;
    todo!()
}

/// Runs the env benchmark.
pub fn bench(args: &EnvBenchArgs) -> anyhow::Result<()> {
    let _ = args;
    todo!()
}
