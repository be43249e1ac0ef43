//! The training runner.

use super::{CancelToken, Hyperparameters, RunObserver};
use std::path::PathBuf;

/// What to train and where its files go.
#[derive(Clone, Debug)]
pub struct TrainRequest {
    /// Resolved hyperparameters.
    pub hyperparameters: Hyperparameters,
    /// Run seed: weights, exploration, replay sampling and track seeds all derive from it.
    pub seed: u64,
    /// Directory for checkpoints (created if missing).
    pub out_dir: PathBuf,
    /// Continue from `out_dir`'s latest checkpoint if there is one.
    pub resume: bool,
}

/// How a training run ended.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainOutcome {
    /// Episodes completed in total (including those before a resume).
    pub episodes_done: u64,
    /// Env frames in total.
    pub global_step: u64,
    /// True when it stopped because of the cancel token (a latest checkpoint was written).
    pub cancelled: bool,
}

/// Trains, reporting every episode and checkpoint to `observer`, until the episode budget is
/// spent or `cancel` is set.
pub fn train(
    request: &TrainRequest,
    observer: &mut dyn RunObserver,
    cancel: &CancelToken,
) -> anyhow::Result<TrainOutcome> {
    let _ = (request, observer, cancel);
    todo!("training runner")
}
