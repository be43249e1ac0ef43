//! `kerb eval`: greedy episodes of a checkpoint, an ensemble, or a finished run's policy, on
//! named track sets or explicit seeds, printed and written as CSV.

use super::EvalArgs;
use anyhow::Context;
use kerb_agent::run::eval::{DEFAULT_EVAL_EPISODES, TEST_TRACK_SEED};
use kerb_agent::run::{
    CancelToken, EpisodeRules, EvalOutcome, EvalRequest, Policy, ReturnSummary, RunEvent,
};
use std::path::{Path, PathBuf};

/// Evaluates from the command line.
pub(super) fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    let (checkpoint, ensemble) = match &args.policy {
        Some(run_dir) => policy_checkpoints(&Policy::read(run_dir)?, run_dir),
        None => (
            args.checkpoint
                .clone()
                .context("--checkpoint is required")?,
            args.ensemble.clone(),
        ),
    };
    let request = EvalRequest {
        checkpoint,
        ensemble,
        episodes: args
            .episodes
            .or(args.tracks.map(|t| t.default_episodes()))
            .unwrap_or(DEFAULT_EVAL_EPISODES),
        seed: args
            .seed
            .or(args.tracks.map(|t| t.first_seed()))
            .unwrap_or(TEST_TRACK_SEED),
        rules: args.rules,
        action_repeat: args.action_repeat.map(usize::from),
        max_episode_steps: None,
        record_gif: args.gif.clone(),
        threads: super::threads_or_all(args.threads),
        domain_randomize: args.domain_randomize,
    };
    let cancel = super::cancel_on_ctrl_c()?;
    let outcome = evaluate_to_csv(&request, args.out.as_deref(), true, &cancel)?;
    match outcome.summary {
        Some(s) => print_summary(&s, &request, args, outcome.trained_episodes),
        None => eprintln!("no episode finished"),
    }
    Ok(())
}

/// The checkpoint files a policy plays in run directory `run_dir`: its first member, and the
/// others as the ensemble.
pub(super) fn policy_checkpoints(policy: &Policy, run_dir: &Path) -> (PathBuf, Vec<PathBuf>) {
    let mut paths = policy.checkpoint_paths(run_dir);
    let first = paths.remove(0);
    (first, paths)
}

/// Plays `request`, writing each episode to the CSV file `out` when given (and to stderr when
/// `echo`).
pub(super) fn evaluate_to_csv(
    request: &EvalRequest,
    out: Option<&Path>,
    echo: bool,
    cancel: &CancelToken,
) -> anyhow::Result<EvalOutcome> {
    let mut writer = out
        .map(|p| {
            csv::Writer::from_path(p).with_context(|| format!("Failed to create {}", p.display()))
        })
        .transpose()?;
    let mut observer = |event: &RunEvent| -> anyhow::Result<()> {
        if let RunEvent::Episode(e) = event {
            if echo {
                eprintln!(
                    "episode {:3}  seed {}  return {:8.2}  tiles {}/{}  steps {}  ({})",
                    e.episode,
                    e.seed,
                    e.episodic_return,
                    e.tiles_visited,
                    e.total_tiles,
                    e.steps,
                    e.end_reason
                );
            }
            if let Some(w) = writer.as_mut() {
                w.serialize(e)?;
                w.flush()?;
            }
        }
        Ok(())
    };
    kerb_agent::run::evaluate(request, &mut observer, cancel)
}

/// One JSON line: the paper's test statistics, and which checkpoint (and ensemble members,
/// when there are any) they belong to.
fn print_summary(s: &ReturnSummary, request: &EvalRequest, args: &EvalArgs, trained: Option<u64>) {
    let shown = |p: &PathBuf| p.display().to_string();
    let rules: EpisodeRules = request.rules;
    println!(
        "{}",
        serde_json::json!({
            "checkpoint": shown(&request.checkpoint),
            "ensemble": request.ensemble.iter().map(shown).collect::<Vec<_>>(),
            "policy": args.policy.as_ref().map(shown),
            "tracks": args.tracks.map(|t| t.name()),
            "seed": request.seed,
            "trained_episodes": trained,
            "rules": rules.name(),
            "episodes": s.count,
            "max": s.max,
            "min": s.min,
            "mean": s.mean,
            "std": s.std,
            "variance": s.variance,
        })
    );
}
