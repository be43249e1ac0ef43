//! The training runner: episodes under the training rules, one learner, checkpoints after every
//! episode (the `latest` slot, where a resumed run continues), periodic checkpoints, and
//! periodic greedy evaluations that keep the `best` checkpoint.
//!
//! State is saved only at episode boundaries, and a boundary counts only once its `latest`
//! checkpoint is written: first the episode's replay segment (see [`crate::replay::ReplayLog`]),
//! then the checkpoint naming how far the log reaches. A run stopped any other way (cancel,
//! signal, kill -9, lost lease) keeps nothing of the episode it was in, learning updates
//! included, and a resumed run plays that episode again from the last boundary, as the
//! uninterrupted run did.

use super::distil::{FinishedRun, distil};
use super::eval::{EvalSettings, evaluate_agent};
use super::events::{CheckpointKind, CheckpointRecord, EpisodeRecord, EvaluationRecord};
use super::policy::{Policy, PolicyRule, Validation};
use super::presets::RunConfig;
use super::rules::{Controller, RuleParams, Transition, play_episode};
use super::{CancelToken, Hyperparameters, ReturnSummary, RunEvent, RunObserver};
use crate::ddqn::{DdqnAgent, Decision};
use crate::preprocess::Preprocessor;
use crate::replay::{ReplayLog, ReplayMark};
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
    /// Episodes completed when the best evaluation was measured (the `best` checkpoint's).
    pub const BEST_EVAL_EPISODE: &str = "run.best_eval_episode";
    /// Every validation so far, in the order they ran (JSON list of
    /// [`Validation`](crate::run::policy::Validation)): what the run's policy is chosen from.
    pub const VALIDATIONS: &str = "run.validations";
    /// How far the replay log (`checkpoints/replay/`) reached when the checkpoint was written (JSON [`ReplayMark`]).
    ///
    /// [`ReplayMark`]: crate::replay::ReplayMark
    pub const REPLAY_MARK: &str = "run.replay_mark";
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
    /// Threads for the gradient step's shards and the evaluations' episodes: speed only, the
    /// run's records and checkpoints are the same for any number.
    pub threads: usize,
}

/// How a training run ended.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainOutcome {
    /// Episodes completed in total (including those before a resume).
    pub episodes_done: u64,
    /// Env frames in total.
    pub global_step: u64,
    /// True when it stopped because of the cancel token (the `latest` checkpoint is the last
    /// episode boundary it completed).
    pub cancelled: bool,
    /// True when it ended before its episode budget because `early_stop_patience`
    /// evaluations in a row did not beat the best.
    pub stopped_early: bool,
    /// What the finished run plays, by its `policy` rule (also written to the run directory's
    /// `policy.json`); none when it was cancelled.
    pub policy: Option<Policy>,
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

/// Episodes a run directory's `latest` checkpoint covers: where `--resume` continues (0 when
/// there is none). Anything recorded about later episodes was written after that boundary and
/// is about to be played again.
pub fn completed_episodes(out_dir: &Path) -> anyhow::Result<u64> {
    let latest = latest_checkpoint(out_dir);
    if !latest.exists() {
        return Ok(0);
    }
    let metadata = crate::checkpoint::read_metadata(&latest)
        .with_context(|| format!("Failed to read {}", latest.display()))?;
    parse_meta(&metadata, meta::EPISODE)
}

/// The policy that `h`'s rule chooses for the finished run in `out_dir`, from the
/// validations and the episode count its `latest` checkpoint records: what the run would have
/// recorded with that rule, `h` being the run's hyperparameters but for the policy's own
/// ([`RunConfig::training_only`]: training does not depend on them). A `distil-K` rule
/// teaches its student from the replay buffer rebuilt from the run's log, on `threads`
/// threads, unless an earlier call saved it; `None` if `cancel` stopped that.
pub fn choose_policy(
    out_dir: &Path,
    h: &Hyperparameters,
    threads: usize,
    cancel: &CancelToken,
) -> anyhow::Result<Option<Policy>> {
    let latest = latest_checkpoint(out_dir);
    let metadata = crate::checkpoint::read_metadata(&latest)
        .with_context(|| format!("Failed to read {}", latest.display()))?;
    let episodes = parse_meta(&metadata, meta::EPISODE)?;
    let validations = parse_validations(&metadata)?;
    let PolicyRule::Distil(teachers) = h.run.policy else {
        return Ok(h.run.policy.choose(&validations, episodes));
    };
    let (mut agent, metadata) =
        DdqnAgent::load(&latest).with_context(|| format!("Failed to load {}", latest.display()))?;
    resume_replay(&mut agent, &metadata, episodes, &replay_log_dir(out_dir))?;
    let run = FinishedRun {
        out_dir,
        hyperparameters: h,
        seed: parse_meta(&metadata, meta::RUN_SEED)?,
        validations: &validations,
        episodes,
        global_step: parse_meta(&metadata, meta::GLOBAL_STEP)?,
        replay: agent.replay(),
        threads,
    };
    distil(&run, teachers, &mut |_: &RunEvent| Ok(()), cancel)
}

/// The replay log's directory inside the checkpoint directory.
const REPLAY_LOG_DIR: &str = "replay";

/// The replay log's directory of a run directory: one segment file per episode.
pub fn replay_log_dir(out_dir: &Path) -> PathBuf {
    checkpoint_dir(out_dir).join(REPLAY_LOG_DIR)
}

/// Where training stands: what a checkpoint restores.
#[derive(Clone)]
struct RunProgress {
    next_episode: u64,
    global_step: u64,
    best_eval: Option<f64>,
    /// Episodes done when `best_eval` was measured (unknown for checkpoints from before it
    /// was recorded: no early stop counts from those).
    best_eval_episode: Option<u64>,
    /// Every validation so far, oldest first.
    validations: Vec<Validation>,
}

impl RunProgress {
    /// Whether the run has gone `early_stop_patience` evaluations without a new best.
    fn patience_spent(&self, run: &RunConfig) -> bool {
        let (Some(patience), Some(best)) = (run.early_stop_patience, self.best_eval_episode) else {
            return false;
        };
        run.eval_interval > 0
            && self.next_episode >= run.early_stop_after
            && self.next_episode - best >= patience * run.eval_interval
    }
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
    let (mut agent, mut progress, mut log) = start_or_resume(request)?;
    agent.set_threads(request.threads);
    let mut env = CarRacing::new(env_options(h));
    let mut preprocessor = Preprocessor::new(&h.agent);
    let rules = RuleParams {
        skipped_tile_penalty: h.run.skipped_tile_penalty,
        ..h.run
            .train_rules
            .params(h.run.action_repeat, h.run.ignore_env_termination)
    };
    while progress.next_episode < h.run.episodes {
        if progress.patience_spent(&h.run) {
            tracing::info!(
                episode = progress.next_episode,
                best = progress.best_eval_episode,
                "no better evaluation for {} evaluations: stopping early",
                h.run.early_stop_patience.unwrap_or_default()
            );
            return finished(request, &progress, true, &agent, observer, cancel);
        }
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
            None,
        )?;
        let (loss_sum, loss_count) = (controller.loss_sum, controller.loss_count);
        let Some(outcome) = played else {
            return Ok(stopped(&progress, true));
        };
        agent.end_episode(episode)?;
        let mut next = progress.clone();
        next.global_step += outcome.frames;
        next.next_episode += 1;
        let record = EpisodeRecord {
            exploration_rate: agent.epsilon(),
            td_loss: (loss_count > 0).then(|| loss_sum / loss_count as f64),
            ..outcome.record(
                episode,
                seed,
                next.global_step,
                started.elapsed().as_secs_f64(),
            )
        };
        observer.on_event(&RunEvent::Episode(record))?;
        if !end_boundary(&agent, request, &mut next, &mut log, observer, cancel)? {
            return Ok(stopped(&progress, true));
        }
        progress = next;
    }
    finished(request, &progress, false, &agent, observer, cancel)
}

/// The outcome of a run that spent its budget or its patience: its policy chosen and written
/// beside its checkpoints.
fn finished(
    request: &TrainRequest,
    progress: &RunProgress,
    stopped_early: bool,
    agent: &DdqnAgent,
    observer: &mut dyn RunObserver,
    cancel: &CancelToken,
) -> anyhow::Result<TrainOutcome> {
    let rule = request.hyperparameters.run.policy;
    let chosen = match rule {
        PolicyRule::Distil(teachers) => {
            let run = FinishedRun {
                out_dir: &request.out_dir,
                hyperparameters: &request.hyperparameters,
                seed: request.seed,
                validations: &progress.validations,
                episodes: progress.next_episode,
                global_step: progress.global_step,
                replay: agent.replay(),
                threads: request.threads,
            };
            distil(&run, teachers, observer, cancel)?
        }
        rule => rule.choose(&progress.validations, progress.next_episode),
    };
    // A stopped distillation starts again when the run is resumed.
    let Some(policy) = chosen else {
        return Ok(stopped(progress, true));
    };
    policy.write(&request.out_dir)?;
    Ok(TrainOutcome {
        stopped_early,
        policy: Some(policy),
        ..stopped(progress, false)
    })
}

/// An evaluation cut short by a cancel covers fewer tracks than the others: it is not
/// reported and cannot become the best.
fn complete(summary: Option<ReturnSummary>, episodes: u64) -> Option<ReturnSummary> {
    summary.filter(|s| s.count == episodes)
}

/// Evaluations and checkpoints due after an episode, the boundary's replay segment, then its
/// `latest` checkpoint. False when a cancel cut the evaluation short: the boundary is not
/// complete, and a resumed run plays the episode again.
fn end_boundary(
    agent: &DdqnAgent,
    request: &TrainRequest,
    progress: &mut RunProgress,
    log: &mut ReplayLog,
    observer: &mut dyn RunObserver,
    cancel: &CancelToken,
) -> anyhow::Result<bool> {
    let run = &request.hyperparameters.run;
    let done = progress.next_episode;
    let mut measured = None;
    if run.eval_interval > 0 && done.is_multiple_of(run.eval_interval) {
        let settings = EvalSettings::for_training(&request.hyperparameters, request.threads);
        let summary = evaluate_agent(
            std::slice::from_ref(agent),
            &settings,
            &mut |_| Ok(()),
            cancel,
        )?;
        let Some(summary) = complete(summary, run.eval_episodes) else {
            return Ok(false);
        };
        observer.on_event(&RunEvent::Evaluation(EvaluationRecord {
            episode: done,
            rules: run.eval_rules,
            summary,
        }))?;
        measured = Some(summary.mean);
        progress.validations.push(Validation {
            episode: done,
            mean: summary.mean,
        });
        if progress.best_eval.is_none_or(|best| summary.mean > best) {
            progress.best_eval = Some(summary.mean);
            progress.best_eval_episode = Some(done);
            save(
                agent,
                request,
                progress,
                CheckpointKind::Best,
                observer,
                measured,
                None,
            )?;
        }
    }
    // A top-K policy may play any validated checkpoint, so each one is kept.
    let validated = measured.is_some() && run.policy.needs_periodic_checkpoints();
    if done.is_multiple_of(run.checkpoint_interval) || validated {
        save(
            agent,
            request,
            progress,
            CheckpointKind::Periodic,
            observer,
            measured,
            None,
        )?;
    }
    let written = log
        .append(done - 1, agent.replay())
        .context("Failed to write the replay log")?;
    tracing::debug!(
        episode = done - 1,
        bytes = written,
        "replay segment written"
    );
    save(
        agent,
        request,
        progress,
        CheckpointKind::Latest,
        observer,
        measured,
        Some(log.mark()),
    )?;
    // Only now does no checkpoint need the segments the buffer has dropped.
    log.prune(agent.replay())
        .context("Failed to prune the replay log")?;
    Ok(true)
}

fn stopped(progress: &RunProgress, cancelled: bool) -> TrainOutcome {
    TrainOutcome {
        episodes_done: progress.next_episode,
        global_step: progress.global_step,
        cancelled,
        stopped_early: false,
        policy: None,
    }
}

/// The env a run's hyperparameters ask for.
pub fn env_options(h: &Hyperparameters) -> EnvOptions {
    EnvOptions {
        max_episode_steps: h.run.max_episode_steps,
        lap_rule: h.run.lap_rule,
        domain_randomize: h.run.domain_randomize,
        ..EnvOptions::default()
    }
}

/// A fresh agent and replay log, or the agent in `out_dir`'s latest checkpoint and the log
/// rebuilt to its boundary when resuming.
fn start_or_resume(request: &TrainRequest) -> anyhow::Result<(DdqnAgent, RunProgress, ReplayLog)> {
    let latest = latest_checkpoint(&request.out_dir);
    let log_dir = replay_log_dir(&request.out_dir);
    if request.resume && latest.exists() {
        let (mut agent, metadata) = DdqnAgent::load(&latest)
            .with_context(|| format!("Failed to load {}", latest.display()))?;
        let progress = RunProgress {
            next_episode: parse_meta(&metadata, meta::EPISODE)?,
            global_step: parse_meta(&metadata, meta::GLOBAL_STEP)?,
            best_eval: metadata.get(meta::BEST_EVAL).and_then(|v| v.parse().ok()),
            best_eval_episode: metadata
                .get(meta::BEST_EVAL_EPISODE)
                .and_then(|v| v.parse().ok()),
            validations: parse_validations(&metadata)?,
        };
        let log = resume_replay(&mut agent, &metadata, progress.next_episode, &log_dir)?;
        tracing::info!(
            episode = progress.next_episode,
            "resuming from {}",
            latest.display()
        );
        return Ok((agent, progress, log));
    }
    let agent = DdqnAgent::new(&request.hyperparameters.agent, request.seed)
        .context("Failed to build the agent")?;
    let log = ReplayLog::create(&log_dir).context("Failed to start the replay log")?;
    let progress = RunProgress {
        next_episode: 0,
        global_step: 0,
        best_eval: None,
        best_eval_episode: None,
        validations: Vec::new(),
    };
    Ok((agent, progress, log))
}

/// The replay buffer a checkpoint names, rebuilt into `agent` from the log (a fresh log for
/// a checkpoint that names none).
fn resume_replay(
    agent: &mut DdqnAgent,
    metadata: &BTreeMap<String, String>,
    episodes: u64,
    log_dir: &Path,
) -> anyhow::Result<ReplayLog> {
    if let Some(mark) = metadata.get(meta::REPLAY_MARK) {
        let mark: ReplayMark = serde_json::from_str(mark)
            .with_context(|| format!("checkpoint metadata `{}` is invalid", meta::REPLAY_MARK))?;
        return agent
            .resume_replay_log(log_dir, episodes, mark)
            .with_context(|| {
                format!(
                    "Failed to rebuild the replay buffer from {}",
                    log_dir.display()
                )
            });
    }
    ReplayLog::create(log_dir).context("Failed to start the replay log")
}

/// The validations a checkpoint records (none in one written before they were recorded).
fn parse_validations(metadata: &BTreeMap<String, String>) -> anyhow::Result<Vec<Validation>> {
    metadata
        .get(meta::VALIDATIONS)
        .map_or(Ok(Vec::new()), |json| serde_json::from_str(json))
        .with_context(|| format!("checkpoint metadata `{}` is invalid", meta::VALIDATIONS))
}

fn parse_meta(metadata: &BTreeMap<String, String>, key: &str) -> anyhow::Result<u64> {
    metadata
        .get(key)
        .with_context(|| format!("checkpoint metadata lacks `{key}`"))?
        .parse()
        .with_context(|| format!("checkpoint metadata `{key}` is not a number"))
}

/// Writes one checkpoint slot and reports it; `replay` records how far the replay log reaches
/// (the `latest` slot, which a resumed run continues).
fn save(
    agent: &DdqnAgent,
    request: &TrainRequest,
    progress: &RunProgress,
    kind: CheckpointKind,
    observer: &mut dyn RunObserver,
    eval_mean_return: Option<f64>,
    replay: Option<ReplayMark>,
) -> anyhow::Result<()> {
    let dir = checkpoint_dir(&request.out_dir);
    let path = match kind {
        CheckpointKind::Latest => dir.join("latest.safetensors"),
        CheckpointKind::Best => dir.join("best.safetensors"),
        CheckpointKind::Periodic => {
            dir.join(format!("episode_{}.safetensors", progress.next_episode))
        }
        CheckpointKind::Distilled => {
            anyhow::bail!("the distilled checkpoint is the distillation's to write")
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
    if let Some(episode) = progress.best_eval_episode {
        extra.insert(meta::BEST_EVAL_EPISODE.to_string(), episode.to_string());
    }
    extra.insert(
        meta::VALIDATIONS.to_string(),
        serde_json::to_string(&progress.validations)?,
    );
    if let Some(mark) = replay {
        extra.insert(meta::REPLAY_MARK.to_string(), serde_json::to_string(&mark)?);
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
    fn a_domain_randomised_run_trains_on_random_colours_and_validates_on_the_plain_ones() {
        let mut h = crate::run::Preset::Kerb.hyperparameters();
        assert!(!env_options(&h).domain_randomize);
        h.run.domain_randomize = true;
        assert!(env_options(&h).domain_randomize);
        let validation = crate::run::eval::EvalSettings::for_training(&h, 1);
        assert!(!validation.env.domain_randomize);
    }

    #[test]
    fn patience_counts_evaluations_since_the_best_from_the_first_allowed_episode() {
        let mut run = crate::run::Preset::Kerb.hyperparameters().run;
        (
            run.eval_interval,
            run.early_stop_patience,
            run.early_stop_after,
        ) = (50, Some(4), 800);
        let at = |next_episode, best| RunProgress {
            next_episode,
            global_step: 0,
            best_eval: Some(900.0),
            best_eval_episode: best,
            validations: Vec::new(),
        };
        assert!(!at(1_100, Some(950)).patience_spent(&run));
        assert!(at(1_150, Some(950)).patience_spent(&run));
        // Too early, however long the best has stood.
        assert!(!at(750, Some(50)).patience_spent(&run));
        assert!(at(800, Some(50)).patience_spent(&run));
        // A checkpoint that does not say when its best was measured, or no patience at all.
        assert!(!at(1_500, None).patience_spent(&run));
        run.early_stop_patience = None;
        assert!(!at(1_500, Some(50)).patience_spent(&run));
    }

    #[test]
    fn only_a_full_evaluation_counts() {
        let full = ReturnSummary::of(&[800.0, 900.0, 700.0]);
        assert_eq!(complete(full, 3), full);
        let cut = ReturnSummary::of(&[950.0, 940.0]);
        assert_eq!(complete(cut, 3), None);
        assert_eq!(complete(None, 3), None);
    }
}
