//! The training runner: episodes under the training rules, one learner, checkpoints after every
//! episode (the `latest` slot, where a resumed run continues), periodic checkpoints, and
//! periodic greedy evaluations that keep the `best` checkpoint.

use super::eval::{EvalSettings, evaluate_agent};
use super::events::{CheckpointKind, CheckpointRecord, EpisodeRecord, EvaluationRecord};
use super::rules::{Controller, Transition, play_episode};
use super::{CancelToken, Hyperparameters, ReturnSummary, RunEvent, RunObserver};
use crate::ddqn::{DdqnAgent, Decision};
use crate::preprocess::Preprocessor;
use anyhow::Context;
use kerb_env::{CarRacing, EnvOptions};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Checkpoint metadata keys the runner adds to the agent's own.
pub mod meta {
    /// Episodes completed when the checkpoint was written.
    pub const EPISODE: &str = "run.episode";
    /// Env frames completed.
    pub const GLOBAL_STEP: &str = "run.global_step";
    /// The run's full hyperparameters (JSON).
    pub const HYPERPARAMETERS: &str = "run.hyperparameters";
    /// The run seed.
    pub const RUN_SEED: &str = "run.seed";
    /// Best mean evaluation return so far.
    pub const BEST_EVAL: &str = "run.best_eval_mean_return";
    /// File name of the replay buffer saved together with this checkpoint, if one was.
    pub const REPLAY: &str = "run.replay";
}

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

/// The track seed of training episode `episode` of run `run_seed`: run 0 drives tracks 0, 1, 2, …
pub fn track_seed(run_seed: u64, episode: u64) -> u64 {
    run_seed.wrapping_mul(1 << 32).wrapping_add(episode)
}

/// The checkpoint directory of a run directory.
pub fn checkpoint_dir(out_dir: &Path) -> PathBuf {
    out_dir.join("checkpoints")
}

/// The `latest` checkpoint of a run directory.
pub fn latest_checkpoint(out_dir: &Path) -> PathBuf {
    checkpoint_dir(out_dir).join("latest.safetensors")
}

/// The replay buffer file saved next to the `latest` checkpoint when a run stops.
const REPLAY_FILE: &str = "replay.bin";

/// Where training stands: what a checkpoint restores.
struct RunProgress {
    next_episode: u64,
    global_step: u64,
    best_eval: Option<f64>,
}

/// Trains, reporting every episode and checkpoint to `observer`, until the episode budget is
/// spent or `cancel` is set.
pub fn train(
    request: &TrainRequest,
    observer: &mut dyn RunObserver,
    cancel: &CancelToken,
) -> anyhow::Result<TrainOutcome> {
    let h = &request.hyperparameters;
    std::fs::create_dir_all(checkpoint_dir(&request.out_dir)).with_context(|| {
        format!(
            "Failed to create {}",
            checkpoint_dir(&request.out_dir).display()
        )
    })?;
    let (mut agent, mut progress) = start_or_resume(request)?;
    let mut env = CarRacing::new(env_options(h));
    let mut preprocessor = Preprocessor::new(&h.agent);
    let rules = h
        .run
        .train_rules
        .params(h.run.action_repeat, h.run.ignore_env_termination);
    while progress.next_episode < h.run.episodes {
        let episode = progress.next_episode;
        let seed = track_seed(request.seed, episode);
        let started = Instant::now();
        let mut controller = Learner::new(&mut agent);
        let played = play_episode(
            &mut env,
            &mut preprocessor,
            &rules,
            seed,
            &mut controller,
            cancel,
            |_| {},
        )?;
        let (loss_sum, loss_count) = (controller.loss_sum, controller.loss_count);
        let Some(outcome) = played else {
            save_for_resume(&agent, request, &progress, observer, None)?;
            return Ok(stopped(&progress, true));
        };
        agent.end_episode(episode);
        progress.global_step += outcome.frames;
        progress.next_episode += 1;
        let record = EpisodeRecord {
            exploration_rate: agent.epsilon(),
            td_loss: (loss_count > 0).then(|| loss_sum / loss_count as f64),
            ..outcome.record(
                episode,
                seed,
                progress.global_step,
                started.elapsed().as_secs_f64(),
            )
        };
        observer.on_event(&RunEvent::Episode(record))?;
        after_episode(&agent, request, &mut progress, observer, cancel)?;
    }
    Ok(stopped(&progress, false))
}

/// When a run stops (cancelled or done), the latest checkpoint is written together with the
/// replay buffer, so `--resume` trains on exactly what an uninterrupted run would have. After a
/// crash only the per-episode checkpoint exists and the buffer refills.
fn save_for_resume(
    agent: &DdqnAgent,
    request: &TrainRequest,
    progress: &RunProgress,
    observer: &mut dyn RunObserver,
    eval_mean_return: Option<f64>,
) -> anyhow::Result<()> {
    let replay = checkpoint_dir(&request.out_dir).join(REPLAY_FILE);
    agent
        .save_replay(&replay)
        .with_context(|| format!("Failed to write {}", replay.display()))?;
    save(
        agent,
        request,
        progress,
        CheckpointKind::Latest,
        observer,
        eval_mean_return,
        true,
    )
}

/// An evaluation cut short by a cancel covers fewer tracks than the others: it is not
/// reported and cannot become the best.
fn complete(summary: Option<ReturnSummary>, episodes: u64) -> Option<ReturnSummary> {
    summary.filter(|s| s.count == episodes)
}

/// Checkpoints and evaluations due after an episode.
fn after_episode(
    agent: &DdqnAgent,
    request: &TrainRequest,
    progress: &mut RunProgress,
    observer: &mut dyn RunObserver,
    cancel: &CancelToken,
) -> anyhow::Result<()> {
    let run = &request.hyperparameters.run;
    let done = progress.next_episode;
    let mut measured = None;
    if run.eval_interval > 0 && done.is_multiple_of(run.eval_interval) {
        let settings = EvalSettings::for_training(&request.hyperparameters);
        let summary = evaluate_agent(agent, &settings, &mut |_| Ok(()), cancel)?;
        if let Some(summary) = complete(summary, run.eval_episodes) {
            observer.on_event(&RunEvent::Evaluation(EvaluationRecord {
                episode: done,
                rules: run.eval_rules,
                summary,
            }))?;
            measured = Some(summary.mean);
            if progress.best_eval.is_none_or(|best| summary.mean > best) {
                progress.best_eval = Some(summary.mean);
                save(
                    agent,
                    request,
                    progress,
                    CheckpointKind::Best,
                    observer,
                    measured,
                    false,
                )?;
            }
        }
    }
    if done.is_multiple_of(run.checkpoint_interval) {
        save(
            agent,
            request,
            progress,
            CheckpointKind::Periodic,
            observer,
            measured,
            false,
        )?;
    }
    if done == run.episodes {
        // The run is complete: its last checkpoint carries the buffer, so it can be extended.
        return save_for_resume(agent, request, progress, observer, measured);
    }
    save(
        agent,
        request,
        progress,
        CheckpointKind::Latest,
        observer,
        measured,
        false,
    )
}

fn stopped(progress: &RunProgress, cancelled: bool) -> TrainOutcome {
    TrainOutcome {
        episodes_done: progress.next_episode,
        global_step: progress.global_step,
        cancelled,
    }
}

/// The env a run's hyperparameters ask for.
pub fn env_options(h: &Hyperparameters) -> EnvOptions {
    EnvOptions {
        max_episode_steps: h.run.max_episode_steps,
        lap_rule: h.run.lap_rule,
        ..EnvOptions::default()
    }
}

/// A fresh agent, or the one in `out_dir`'s latest checkpoint when resuming.
fn start_or_resume(request: &TrainRequest) -> anyhow::Result<(DdqnAgent, RunProgress)> {
    let latest = latest_checkpoint(&request.out_dir);
    if request.resume && latest.exists() {
        let (mut agent, metadata) = DdqnAgent::load(&latest)
            .with_context(|| format!("Failed to load {}", latest.display()))?;
        if let Some(name) = metadata.get(meta::REPLAY) {
            let replay = checkpoint_dir(&request.out_dir).join(name);
            agent
                .load_replay(&replay)
                .with_context(|| format!("Failed to load {}", replay.display()))?;
        }
        let progress = RunProgress {
            next_episode: parse_meta(&metadata, meta::EPISODE)?,
            global_step: parse_meta(&metadata, meta::GLOBAL_STEP)?,
            best_eval: metadata.get(meta::BEST_EVAL).and_then(|v| v.parse().ok()),
        };
        tracing::info!(
            episode = progress.next_episode,
            "resuming from {}",
            latest.display()
        );
        return Ok((agent, progress));
    }
    let agent = DdqnAgent::new(&request.hyperparameters.agent, request.seed)
        .context("Failed to build the agent")?;
    Ok((
        agent,
        RunProgress {
            next_episode: 0,
            global_step: 0,
            best_eval: None,
        },
    ))
}

fn parse_meta(metadata: &BTreeMap<String, String>, key: &str) -> anyhow::Result<u64> {
    metadata
        .get(key)
        .with_context(|| format!("checkpoint metadata lacks `{key}`"))?
        .parse()
        .with_context(|| format!("checkpoint metadata `{key}` is not a number"))
}

/// Writes one checkpoint slot and reports it; `with_replay` records that the replay file beside
/// it belongs to this checkpoint.
fn save(
    agent: &DdqnAgent,
    request: &TrainRequest,
    progress: &RunProgress,
    kind: CheckpointKind,
    observer: &mut dyn RunObserver,
    eval_mean_return: Option<f64>,
    with_replay: bool,
) -> anyhow::Result<()> {
    let dir = checkpoint_dir(&request.out_dir);
    let path = match kind {
        CheckpointKind::Latest => dir.join("latest.safetensors"),
        CheckpointKind::Best => dir.join("best.safetensors"),
        CheckpointKind::Periodic => {
            dir.join(format!("episode_{}.safetensors", progress.next_episode))
        }
    };
    let mut extra = BTreeMap::new();
    extra.insert(meta::EPISODE.to_string(), progress.next_episode.to_string());
    extra.insert(
        meta::GLOBAL_STEP.to_string(),
        progress.global_step.to_string(),
    );
    extra.insert(
        meta::HYPERPARAMETERS.to_string(),
        serde_json::to_string(&request.hyperparameters)?,
    );
    extra.insert(meta::RUN_SEED.to_string(), request.seed.to_string());
    if let Some(best) = progress.best_eval {
        extra.insert(meta::BEST_EVAL.to_string(), best.to_string());
    }
    if with_replay {
        extra.insert(meta::REPLAY.to_string(), REPLAY_FILE.to_string());
    }
    agent
        .save(&path, &extra)
        .with_context(|| format!("Failed to write {}", path.display()))?;
    observer.on_event(&RunEvent::Checkpoint(CheckpointRecord {
        kind,
        episode: progress.next_episode,
        global_step: progress.global_step,
        path,
        eval_mean_return,
    }))
}

/// The training controller: ε-greedy decisions, every transition remembered and learnt from.
struct Learner<'a> {
    agent: &'a mut DdqnAgent,
    loss_sum: f64,
    loss_count: u64,
}

impl<'a> Learner<'a> {
    fn new(agent: &'a mut DdqnAgent) -> Self {
        Learner {
            agent,
            loss_sum: 0.0,
            loss_count: 0,
        }
    }
}

impl Controller for Learner<'_> {
    fn decide(&mut self, state: &[u8]) -> anyhow::Result<Decision> {
        Ok(self.agent.act(state)?)
    }

    fn observe(&mut self, t: Transition<'_>) -> anyhow::Result<()> {
        self.agent.remember(
            t.state,
            t.action,
            t.reward as f32,
            t.next_state,
            t.terminal,
            t.episode_end,
        )?;
        if let Some(loss) = self.agent.learn()? {
            self.loss_sum += loss as f64;
            self.loss_count += 1;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_full_evaluation_counts() {
        let full = ReturnSummary::of(&[800.0, 900.0, 700.0]);
        assert_eq!(complete(full, 3), full);
        let cut = ReturnSummary::of(&[950.0, 940.0]);
        assert_eq!(complete(cut, 3), None);
        assert_eq!(complete(None, 3), None);
    }
}
