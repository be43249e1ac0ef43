//! `kerb train` and `kerb eval`.

use super::{EvalArgs, TrainArgs};

/// Trains from the command line.
pub fn train(args: &TrainArgs) -> anyhow::Result<()> {
    let _ = args;
    todo!()
}

/// Evaluates from the command line.
pub fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    let _ = args;
    todo!()
}
