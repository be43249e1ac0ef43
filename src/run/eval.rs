//! The evaluation runner: greedy episodes of a checkpoint on fixed seeds.

use super::{CancelToken, EpisodeRules, ReturnSummary, RunObserver};
use std::path::PathBuf;

/// What to evaluate.
#[derive(Clone, Debug)]
pub struct EvalRequest {
    /// The checkpoint file.
    pub checkpoint: PathBuf,
    /// Number of episodes.
    pub episodes: u64,
    /// Track seed of episode 0; episode i uses `seed + i`.
    pub seed: u64,
    /// Episode rules.
    pub rules: EpisodeRules,
    /// Env step limit for `standard` rules (Gymnasium's 1000 by default).
    pub max_episode_steps: Option<u32>,
    /// Write the first episode as an animated GIF here.
    pub record_gif: Option<PathBuf>,
}

/// How an evaluation ended.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalOutcome {
    /// Statistics of the finished episodes' returns (`None` if cancelled before the first).
    pub summary: Option<ReturnSummary>,
    /// True when it stopped because of the cancel token.
    pub cancelled: bool,
}

/// Runs the evaluation, reporting each episode to `observer`.
pub fn evaluate(
    request: &EvalRequest,
    observer: &mut dyn RunObserver,
    cancel: &CancelToken,
) -> anyhow::Result<EvalOutcome> {
    let _ = (request, observer, cancel);
    todo!("evaluation runner")
}
