//! The evaluation runner: greedy episodes of an agent on fixed seeds under chosen rules. Used
//! on a checkpoint file ([`evaluate`]) and inside training ([`evaluate_agent`]). An evaluation
//! may also play an ensemble of checkpoints: greedy on the mean of their Q-values.

use super::events::EpisodeRecord;
use super::rules::{Controller, EpisodeOutcome, FrameSink, RuleParams, Transition, play_episode};
use super::train::{env_options, meta};
use super::{CancelToken, EpisodeRules, Hyperparameters, ReturnSummary, RunEvent, RunObserver};
use crate::AgentConfig;
use crate::ddqn::{DdqnAgent, Decision, argmax};
use crate::network::N_ACTIONS;
use crate::preprocess::Preprocessor;
use anyhow::{Context, bail};
use kerb_env::{CarRacing, EnvOptions, GifRecorder, PictureError, STATE_H, STATE_W};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::Instant;

pub use kerb_env::TrackSet;
pub use kerb_env::{HELDOUT_TRACK_SEED, TEST_TRACK_SEED, VALIDATION_TRACK_SEED};

/// Episodes of an evaluation that names no count.
pub const DEFAULT_EVAL_EPISODES: u64 = 10;

/// What to evaluate.
#[derive(Clone, Debug)]
pub struct EvalRequest {
    /// The checkpoint file; its run settings (action repeat, lap rule) are the evaluation's.
    pub checkpoint: PathBuf,
    /// Further checkpoints whose Q-values are averaged with `checkpoint`'s, the greedy action
    /// taken on the mean (empty: `checkpoint` alone). Each must read states as `checkpoint`
    /// does (the same preprocessing and frame stack, hence the same network shape).
    pub ensemble: Vec<PathBuf>,
    /// Number of episodes.
    pub episodes: u64,
    /// Track seed of episode 0; episode i uses `seed + i`.
    pub seed: u64,
    /// Episode rules.
    pub rules: EpisodeRules,
    /// Env frames per decision; `None` takes the checkpoint's
    /// ([`RunConfig::evaluation_action_repeat`](super::presets::RunConfig::evaluation_action_repeat)),
    /// or 1 for weights that carry no run settings. `seed-test` rules always decide every frame.
    pub action_repeat: Option<usize>,
    /// Env step limit; `None` takes the rules' own ([`EpisodeRules::default_step_limit`]:
    /// 1000 for `standard`, none for `seed-test`).
    pub max_episode_steps: Option<u32>,
    /// Write the first episode as an animated GIF here.
    pub record_gif: Option<PathBuf>,
    /// Threads that play episodes at once (speed only: the records are the same).
    pub threads: usize,
    /// Play Gymnasium's domain-randomised colours (each episode's drawn at its reset, before
    /// its track, so the tracks are other than the plain seeds').
    pub domain_randomize: bool,
}

/// How an evaluation ended.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalOutcome {
    /// Statistics of the finished episodes' returns (`None` if cancelled before the first).
    pub summary: Option<ReturnSummary>,
    /// True when it stopped because of the cancel token.
    pub cancelled: bool,
    /// Training episodes behind the checkpoint, when it came from a kerb training run.
    pub trained_episodes: Option<u64>,
}

/// Everything an evaluation needs besides the agent.
#[derive(Clone, Debug)]
pub struct EvalSettings {
    /// The agent's input pipeline.
    pub agent: AgentConfig,
    /// Frames per decision (the rules may override it: `seed-test` decides every frame).
    pub action_repeat: usize,
    /// Rules.
    pub rules: EpisodeRules,
    /// Env options.
    pub env: EnvOptions,
    /// Episodes.
    pub episodes: u64,
    /// Track seed of episode 0.
    pub seed: u64,
    /// Record the first episode's frames as a GIF here.
    pub record_gif: Option<PathBuf>,
    /// Threads that play episodes at once (speed only: the records are the same).
    pub threads: usize,
}

impl EvalSettings {
    /// The periodic evaluation of a training run, on up to `threads` threads.
    pub fn for_training(h: &Hyperparameters, threads: usize) -> Self {
        EvalSettings {
            agent: h.agent.clone(),
            action_repeat: h.run.evaluation_action_repeat(),
            rules: h.run.eval_rules,
            env: EnvOptions {
                max_episode_steps: h.run.eval_rules.default_step_limit(),
                // A run's choices are made on the colours it is tested on.
                domain_randomize: false,
                ..env_options(h)
            },
            episodes: h.run.eval_episodes,
            seed: h.run.eval_seed,
            record_gif: None,
            threads,
        }
    }

    fn rule_params(&self) -> RuleParams {
        self.rules.params(self.action_repeat, false)
    }
}

/// Evaluates the checkpoint of `request`, reporting each episode to `observer`.
pub fn evaluate(
    request: &EvalRequest,
    observer: &mut dyn RunObserver,
    cancel: &CancelToken,
) -> anyhow::Result<EvalOutcome> {
    let (agent, metadata) = load_agent(&request.checkpoint)?;
    let mut agents = vec![agent];
    for path in &request.ensemble {
        let (member, _) = load_agent(path)?;
        if !reads_states_alike(member.config(), agents[0].config()) {
            bail!(
                "{} reads states otherwise than {} (preprocessing or frame stack): an ensemble's members act on one state",
                path.display(),
                request.checkpoint.display()
            );
        }
        agents.push(member);
    }
    let agent = &agents[0];
    let trained: Option<Hyperparameters> = metadata
        .get(meta::HYPERPARAMETERS)
        .map(|json| serde_json::from_str(json))
        .transpose()
        .context("checkpoint hyperparameters are not valid JSON")?;
    let settings = EvalSettings {
        agent: agent.config().clone(),
        // Weights brought from elsewhere carry no run settings: decide every frame.
        action_repeat: request
            .action_repeat
            .or(trained.as_ref().map(|h| h.run.evaluation_action_repeat()))
            .unwrap_or(1),
        rules: request.rules,
        env: EnvOptions {
            max_episode_steps: request
                .max_episode_steps
                .or(request.rules.default_step_limit()),
            lap_rule: trained
                .as_ref()
                .map_or(Default::default(), |h| h.run.lap_rule),
            domain_randomize: request.domain_randomize,
            ..EnvOptions::default()
        },
        episodes: request.episodes,
        seed: request.seed,
        record_gif: request.record_gif.clone(),
        threads: request.threads,
    };
    let mut report = |record: EpisodeRecord| observer.on_event(&RunEvent::Episode(record));
    let summary = evaluate_agent(&agents, &settings, &mut report, cancel)?;
    Ok(EvalOutcome {
        summary,
        cancelled: cancel.is_cancelled(),
        trained_episodes: metadata.get(meta::EPISODE).and_then(|e| e.parse().ok()),
    })
}

/// True when two agents preprocess and stack frames alike, so that they share a network shape
/// and can act on the same state (their learning settings may differ).
fn reads_states_alike(a: &AgentConfig, b: &AgentConfig) -> bool {
    (a.preprocess, a.gray_crop, a.frame_stack) == (b.preprocess, b.gray_crop, b.frame_stack)
}

/// Loads a checkpoint's agent and metadata, naming the file on failure.
fn load_agent(path: &Path) -> anyhow::Result<(DdqnAgent, BTreeMap<String, String>)> {
    DdqnAgent::load(path).with_context(|| format!("Failed to load {}", path.display()))
}

/// Plays `settings.episodes` greedy episodes on up to `settings.threads` threads, handing
/// each record to `on_episode` in episode order. Returns the summary of the episodes finished
/// before the first that did not (a cancel): `None` if none finished. `agents` is one agent,
/// or an ensemble played greedy on the mean of its Q-values (none is an error).
///
/// Episodes are independent (each its own track, the agents only read), so which thread plays
/// one changes nothing but the wall time.
pub fn evaluate_agent(
    agents: &[DdqnAgent],
    settings: &EvalSettings,
    on_episode: &mut dyn FnMut(EpisodeRecord) -> anyhow::Result<()>,
    cancel: &CancelToken,
) -> anyhow::Result<Option<ReturnSummary>> {
    anyhow::ensure!(!agents.is_empty(), "an evaluation needs an agent to play");
    let episodes = settings.episodes;
    let threads = settings.threads.clamp(1, episodes.max(1) as usize);
    let next = AtomicU64::new(0);
    let stop = AtomicBool::new(false);
    let (sender, receiver) = mpsc::channel();
    std::thread::scope(|scope| {
        for _ in 0..threads {
            let sender = sender.clone();
            let (next, stop) = (&next, &stop);
            scope.spawn(move || {
                let mut player = EpisodePlayer::new(agents, settings);
                while !stop.load(Ordering::Relaxed) {
                    let episode = next.fetch_add(1, Ordering::Relaxed);
                    if episode >= episodes {
                        break;
                    }
                    let played = player.play(episode, cancel);
                    if !matches!(played, Ok(Some(_))) {
                        stop.store(true, Ordering::Relaxed);
                    }
                    if sender.send((episode, played)).is_err() {
                        break;
                    }
                }
            });
        }
        drop(sender);
        let reported = report_in_order(receiver, on_episode);
        // Whatever ended the reporting, no worker starts another episode.
        stop.store(true, Ordering::Relaxed);
        reported
    })
}

/// One finished evaluation episode: its outcome, track seed and wall time.
type Played = Option<(EpisodeOutcome, u64, f64)>;

/// Reports episodes as they complete a gapless prefix, until every worker is done, the first
/// episode that did not finish (a cancel), or an error; returns the reported returns' summary.
fn report_in_order(
    receiver: mpsc::Receiver<(u64, anyhow::Result<Played>)>,
    on_episode: &mut dyn FnMut(EpisodeRecord) -> anyhow::Result<()>,
) -> anyhow::Result<Option<ReturnSummary>> {
    let mut waiting = BTreeMap::new();
    let mut returns = Vec::new();
    let mut global_step = 0;
    'receive: for (episode, played) in receiver {
        waiting.insert(episode, played);
        while let Some(played) = waiting.remove(&(returns.len() as u64)) {
            let Some((outcome, seed, wall_time_s)) = played? else {
                break 'receive;
            };
            global_step += outcome.frames;
            returns.push(outcome.raw_return);
            let episode = returns.len() as u64 - 1;
            on_episode(outcome.record(episode, seed, global_step, wall_time_s))?;
        }
    }
    Ok(ReturnSummary::of(&returns))
}

/// One thread's env and input pipeline, playing greedy evaluation episodes.
struct EpisodePlayer<'a> {
    agents: &'a [DdqnAgent],
    settings: &'a EvalSettings,
    rules: RuleParams,
    env: CarRacing,
    preprocessor: Preprocessor,
}

impl<'a> EpisodePlayer<'a> {
    fn new(agents: &'a [DdqnAgent], settings: &'a EvalSettings) -> Self {
        EpisodePlayer {
            agents,
            settings,
            rules: settings.rule_params(),
            env: CarRacing::new(settings.env.clone()),
            preprocessor: Preprocessor::new(&settings.agent),
        }
    }

    /// Plays evaluation episode `episode` (recorded as a GIF when it is the first and one is
    /// asked for); `None` when a cancel cut it short.
    fn play(&mut self, episode: u64, cancel: &CancelToken) -> anyhow::Result<Played> {
        let seed = self.settings.seed.wrapping_add(episode);
        let started = Instant::now();
        let mut recorder = match (&self.settings.record_gif, episode) {
            (Some(path), 0) => Some(ReplayRecorder::create(path)?),
            _ => None,
        };
        let mut push = recorder.as_mut().map(|r| move |frame: &[u8]| r.push(frame));
        let frames: FrameSink<'_> = push.as_mut().map(|p| p as &mut dyn FnMut(&[u8]));
        let played = play_episode(
            &mut self.env,
            &mut self.preprocessor,
            &self.rules,
            seed,
            &mut Greedy(self.agents),
            cancel,
            frames,
        )?;
        let Some(outcome) = played else {
            return Ok(None);
        };
        if let Some(r) = recorder {
            r.finish()?;
        }
        Ok(Some((outcome, seed, started.elapsed().as_secs_f64())))
    }
}

/// Upscale of the recorded 96×96 observations.
const REPLAY_SCALE: usize = 2;

/// Records an episode's observations as a GIF; the first write error is kept and reported at
/// the end, since frames arrive inside the episode loop.
struct ReplayRecorder {
    gif: GifRecorder,
    error: Option<PictureError>,
}

impl ReplayRecorder {
    fn create(path: &Path) -> anyhow::Result<Self> {
        let gif = GifRecorder::create(path, STATE_W, STATE_H, REPLAY_SCALE)
            .with_context(|| format!("Failed to create {}", path.display()))?;
        Ok(ReplayRecorder { gif, error: None })
    }

    fn push(&mut self, frame: &[u8]) {
        if self.error.is_none() {
            self.error = self.gif.push(frame).err();
        }
    }

    fn finish(self) -> anyhow::Result<()> {
        if let Some(e) = self.error {
            return Err(e).context("Failed to record the replay GIF");
        }
        self.gif.finish().context("Failed to write the replay GIF")
    }
}

/// The evaluation controller: greedy on one agent's Q-values or an ensemble's mean, learns
/// nothing.
struct Greedy<'a>(&'a [DdqnAgent]);

impl Controller for Greedy<'_> {
    fn decide(&mut self, state: &[u8]) -> anyhow::Result<Decision> {
        match self.0 {
            [agent] => Ok(agent.greedy(state)?),
            agents => ensemble_greedy(agents, state),
        }
    }

    fn observe(&mut self, _: Transition<'_>) -> anyhow::Result<()> {
        Ok(())
    }
}

/// The greedy decision on the mean of `agents`' Q-values. The argmax is taken on their sum,
/// added in member order: the same action as the mean's without a division's rounding, and
/// the same on whichever thread plays it.
fn ensemble_greedy(agents: &[DdqnAgent], state: &[u8]) -> anyhow::Result<Decision> {
    let mut sum = [0f32; N_ACTIONS];
    for agent in agents {
        for (s, q) in sum.iter_mut().zip(agent.q_values(state)?) {
            *s += q;
        }
    }
    let action = argmax(&sum);
    Ok(Decision {
        action,
        max_q: sum[action] / agents.len() as f32,
        explored: false,
    })
}
