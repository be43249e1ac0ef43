//! Episode rules: how decisions map to env frames, how rewards are shaped, and when an episode
//! ends. Each rule set is named and defined once here, and one loop, [`play_episode`], plays
//! every rule set for both training and evaluation.

use super::CancelToken;
use super::events::EpisodeRecord;
use crate::ddqn::Decision;
use crate::preprocess::{Preprocessor, road_visible};
use kerb_env::{Action, CarRacing};
use serde_with::{DeserializeFromStr, SerializeDisplay};
use strum::{Display, EnumString, IntoStaticStr, VariantNames};

/// A named set of episode rules.
#[derive(Clone, Copy, Debug, PartialEq, Eq, EnumString, IntoStaticStr, Display)]
#[strum(serialize_all = "kebab-case")]
#[derive(VariantNames, SerializeDisplay, DeserializeFromStr)]
pub enum EpisodeRules {
    /// The seed code's training loop: action held `action_repeat` (3) frames with rewards summed;
    /// 100 negative decisions in a row end it (that decision is not stored); decision rewards
    /// clipped to [−10, +1]; ends when the clipped total drops to −5 or no road is visible; env
    /// termination ignored while `ignore_env_termination` is set (the seed code's `done` bug).
    SeedTrain,
    /// The seed code's test loop: one frame per decision, raw rewards; ends after 300
    /// consecutive negative frames, on env termination, or when the total reaches −5.
    SeedTest,
    /// The full Gymnasium episode: until terminated or truncated at the step limit, no early
    /// stop. "Solved" (≥ 900 mean over 100 episodes) is defined under these rules.
    Standard,
    /// `standard` for training, but an episode that has gone [`KERB_TRAIN_PATIENCE`] decisions
    /// without a positive reward (the car is lost) is cut short (a truncation: its last state
    /// still bootstraps).
    KerbTrain,
    /// `kerb-train` with the cut made a termination: the last decision of a lost car does not
    /// bootstrap, so a car that stops (and sees the same view for ever) or wanders the grass is
    /// valued as the end of its return, not within (1 − γ)·Q of driving on.
    KerbTrainTerminal,
}

/// Decisions without a positive reward after which `kerb-train` (and `kerb-train-terminal`)
/// gives up on an episode: with the `kerb` preset's 2 frames per decision that is 2 s of
/// driving (100 frames at 50 per second) without reaching a new tile.
pub const KERB_TRAIN_PATIENCE: u64 = 50;

/// What a negative streak counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StreakUnit {
    /// Decisions whose summed reward is negative.
    Decisions,
    /// Env frames with a negative reward.
    Frames,
}

/// What becomes of the decision that completes a negative streak.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StreakEnding {
    /// The episode ends before it is stored (the seed code's loops break first).
    Unstored,
    /// Stored as a truncation: the state after it still bootstraps.
    Truncation,
    /// Stored as a termination: no bootstrap from the state after it.
    Termination,
}

/// Consecutive negative rewards that end an episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NegativeStreak {
    /// How many in a row.
    pub limit: u64,
    /// What is counted.
    pub unit: StreakUnit,
    /// What the decision that reaches the limit becomes.
    pub ending: StreakEnding,
}

/// Why an episode ended; the names are the `end_reason` of episode records.
#[derive(Clone, Copy, Debug, PartialEq, Eq, EnumString, IntoStaticStr, Display)]
#[strum(serialize_all = "kebab-case")]
pub enum EndReason {
    /// The env terminated (the lap finished or the car left the playfield) and the rules
    /// honour it.
    Terminated,
    /// The env's step limit.
    Truncated,
    /// The rules' [`NegativeStreak`] ran out.
    NegativeStreak,
    /// The total fell to the rules' floor.
    TotalFloor,
    /// The view showed no road.
    RoadNotVisible,
}

/// The concrete parameters behind a rule name.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RuleParams {
    /// Env frames per decision.
    pub action_repeat: usize,
    /// Consecutive negative rewards that end the episode.
    pub negative_streak: Option<NegativeStreak>,
    /// Clip each decision reward into this range before learning and totalling.
    pub reward_clip: Option<(f64, f64)>,
    /// End when the (clipped, if clipping) total falls to this value or below.
    pub stop_at_total: Option<f64>,
    /// End when the preprocessed view shows no road.
    pub require_road: bool,
    /// End on the env's own termination (and cut the bootstrap there).
    pub honour_termination: bool,
    /// Taken off a decision's shaped reward for each tile it passed without touching (see
    /// [`SkipTracker`]); 0 for every named rule set, a training run's `skipped_tile_penalty`
    /// sets it (evaluations keep 0).
    pub skipped_tile_penalty: f64,
}

impl EpisodeRules {
    /// The rule sets an evaluation may run under: the seed code's test loop and the full
    /// Gymnasium episode (the training rules shape rewards and end episodes early).
    pub const EVALUATION: [EpisodeRules; 2] = [EpisodeRules::SeedTest, EpisodeRules::Standard];

    /// Whether an evaluation may run under these rules (see [`EpisodeRules::EVALUATION`]).
    pub fn evaluates(self) -> bool {
        Self::EVALUATION.contains(&self)
    }

    /// The stable name used in configs, CSV and the API.
    pub fn name(self) -> &'static str {
        self.into()
    }

    /// The env step limit these rules imply when none is given: Gymnasium's 1000 for the
    /// standard episode, none for the seed code's loops (they end by their own rules).
    pub fn default_step_limit(self) -> Option<u32> {
        match self {
            EpisodeRules::Standard | EpisodeRules::KerbTrain | EpisodeRules::KerbTrainTerminal => {
                Some(kerb_env::MAX_EPISODE_STEPS)
            }
            EpisodeRules::SeedTrain | EpisodeRules::SeedTest => None,
        }
    }

    /// The parameters of these rules for an agent that repeats each action `action_repeat`
    /// frames (`seed-test` always decides every frame, as the seed code's test did).
    pub fn params(self, action_repeat: usize, ignore_env_termination: bool) -> RuleParams {
        let open = RuleParams {
            action_repeat,
            negative_streak: None,
            reward_clip: None,
            stop_at_total: None,
            require_road: false,
            honour_termination: true,
            skipped_tile_penalty: 0.0,
        };
        match self {
            EpisodeRules::SeedTrain => RuleParams {
                negative_streak: Some(NegativeStreak {
                    limit: 100,
                    unit: StreakUnit::Decisions,
                    ending: StreakEnding::Unstored,
                }),
                reward_clip: Some((-10.0, 1.0)),
                stop_at_total: Some(-5.0),
                require_road: true,
                honour_termination: !ignore_env_termination,
                ..open
            },
            EpisodeRules::SeedTest => RuleParams {
                action_repeat: 1,
                negative_streak: Some(NegativeStreak {
                    limit: 300,
                    unit: StreakUnit::Frames,
                    ending: StreakEnding::Unstored,
                }),
                stop_at_total: Some(-5.0),
                ..open
            },
            EpisodeRules::Standard => open,
            EpisodeRules::KerbTrain => RuleParams {
                negative_streak: Some(kerb_train_streak(StreakEnding::Truncation)),
                ..open
            },
            EpisodeRules::KerbTrainTerminal => RuleParams {
                negative_streak: Some(kerb_train_streak(StreakEnding::Termination)),
                ..open
            },
        }
    }
}

/// `kerb-train`'s streak: [`KERB_TRAIN_PATIENCE`] decisions, ending as `ending`.
fn kerb_train_streak(ending: StreakEnding) -> NegativeStreak {
    NegativeStreak {
        limit: KERB_TRAIN_PATIENCE,
        unit: StreakUnit::Decisions,
        ending,
    }
}

impl NegativeStreak {
    /// The limit, when it counts `unit`.
    fn counting(streak: Option<NegativeStreak>, unit: StreakUnit) -> Option<NegativeStreak> {
        streak.filter(|s| s.unit == unit)
    }
}

/// One decision's experience, as a learner sees it.
#[derive(Debug)]
pub struct Transition<'a> {
    /// State the decision was taken in.
    pub state: &'a [u8],
    /// Paper action index.
    pub action: usize,
    /// Shaped (clipped where the rules clip) decision reward.
    pub reward: f64,
    /// State after the decision.
    pub next_state: &'a [u8],
    /// The env terminated and the rules honour it, or the rules end a lost car's episode as a
    /// termination: no bootstrap from `next_state`.
    pub terminal: bool,
    /// The episode ends after this transition.
    pub episode_end: bool,
}

/// Picks actions and, when training, learns from each transition.
pub trait Controller {
    /// Chooses the action for `state`.
    fn decide(&mut self, state: &[u8]) -> anyhow::Result<Decision>;
    /// Receives each stored transition (evaluation ignores them).
    fn observe(&mut self, transition: Transition<'_>) -> anyhow::Result<()>;
}

/// What one played episode amounted to.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeOutcome {
    /// Env frames stepped.
    pub frames: u64,
    /// Decisions taken.
    pub decisions: u64,
    /// Sum of raw env rewards.
    pub raw_return: f64,
    /// Sum of shaped rewards, when the rules clip.
    pub clipped_return: Option<f64>,
    /// Tiles visited at the end.
    pub tiles_visited: u64,
    /// Tiles on the track.
    pub total_tiles: u64,
    /// Mean of the chosen decisions' max Q.
    pub mean_max_q: Option<f64>,
    /// Why it ended.
    pub end_reason: EndReason,
}

impl EpisodeOutcome {
    /// The event record of this outcome (evaluation values for ε and loss; training sets its
    /// own).
    pub fn record(
        &self,
        episode: u64,
        seed: u64,
        global_step: u64,
        wall_time_s: f64,
    ) -> EpisodeRecord {
        EpisodeRecord {
            episode,
            seed,
            steps: self.frames,
            decisions: self.decisions,
            episodic_return: self.raw_return,
            clipped_return: self.clipped_return,
            tiles_visited: self.tiles_visited,
            total_tiles: self.total_tiles,
            exploration_rate: 0.0,
            td_loss: None,
            q_values: self.mean_max_q,
            global_step,
            wall_time_s,
            end_reason: self.end_reason.to_string(),
        }
    }
}

/// Per-decision result of stepping the env `action_repeat` frames.
struct DecisionStep {
    raw_reward: f64,
    frames: u64,
    terminated: bool,
    truncated: bool,
    negative_frame_streak_hit: bool,
}

/// Mutable bookkeeping of one episode in progress.
#[derive(Default)]
struct Tally {
    frames: u64,
    decisions: u64,
    raw_return: f64,
    shaped_return: f64,
    negative_decisions: u64,
    negative_frames: u64,
    q_sum: f64,
    /// Followed only when the rules penalise skipped tiles.
    skips: Option<SkipTracker>,
}

/// Follows the car round the lap to find the tiles it passes without touching: a newly
/// visited tile up to half a lap ahead of the furthest one reached moves that front there, and
/// every tile between them still unvisited counts as skipped, once. Tiles reached behind the
/// front (driving backwards, or picking up a skipped tile later) move nothing.
#[derive(Debug)]
struct SkipTracker {
    /// The env's visited flags as of the last update.
    seen: Vec<bool>,
    /// Tiles already counted as skipped.
    skipped: Vec<bool>,
    /// The tile furthest along the lap reached so far.
    front: usize,
}

impl SkipTracker {
    /// Starts from the tiles visited at reset (the car stands on the start line).
    fn new(visited: &[bool]) -> SkipTracker {
        let mut tracker = SkipTracker {
            seen: vec![false; visited.len()],
            skipped: vec![false; visited.len()],
            front: 0,
        };
        tracker.update(visited);
        tracker
    }

    /// Tiles newly passed without a touch, given the env's visited flags now.
    fn update(&mut self, visited: &[bool]) -> u64 {
        let n = visited.len();
        let ahead = |front: usize, tile: usize| (tile + n - front) % n;
        let mut reached: Vec<usize> = (0..n).filter(|&i| visited[i] && !self.seen[i]).collect();
        reached.sort_by_key(|&tile| ahead(self.front, tile));
        let mut newly_skipped = 0;
        for tile in reached {
            self.seen[tile] = true;
            let distance = ahead(self.front, tile);
            if distance == 0 || distance > n / 2 {
                continue;
            }
            for passed in (1..distance).map(|k| (self.front + k) % n) {
                if !self.seen[passed] && !self.skipped[passed] {
                    self.skipped[passed] = true;
                    newly_skipped += 1;
                }
            }
            self.front = tile;
        }
        newly_skipped
    }
}

/// Where every frame of an episode goes, for a caller that records them (a GIF). With one,
/// each frame is drawn as it is stepped; without, only a decision's last frame is drawn, the
/// only one the agent sees: the frame is a pure function of the state, so its pixels are the
/// same, and the frames an action is held for cost their physics only.
pub type FrameSink<'a> = Option<&'a mut dyn FnMut(&[u8])>;

/// Plays one episode on the track of `seed` under `rules`, feeding `controller`. Returns
/// `None` if `cancel` was set before the episode ended (the partial episode is dropped).
pub fn play_episode(
    env: &mut CarRacing,
    preprocessor: &mut Preprocessor,
    rules: &RuleParams,
    seed: u64,
    controller: &mut dyn Controller,
    cancel: &CancelToken,
    mut frames: FrameSink<'_>,
) -> anyhow::Result<Option<EpisodeOutcome>> {
    let first = env.reset(seed);
    let mut state = preprocessor.reset(first)?.to_vec();
    if let Some(sink) = frames.as_deref_mut() {
        sink(env.observation());
    }
    let mut tally = Tally {
        skips: (rules.skipped_tile_penalty > 0.0)
            .then(|| env.visited_tiles().map(SkipTracker::new))
            .transpose()?,
        ..Tally::default()
    };
    loop {
        if cancel.is_cancelled() {
            return Ok(None);
        }
        let decision = controller.decide(&state)?;
        tally.q_sum += decision.max_q as f64;
        let step = step_decision(env, rules, decision.action, &mut tally, &mut frames)?;
        tally.frames += step.frames;
        tally.decisions += 1;
        if step.negative_frame_streak_hit {
            return finish(env, &tally, rules, EndReason::NegativeStreak).map(Some);
        }
        tally.raw_return += step.raw_reward;
        let streak = NegativeStreak::counting(rules.negative_streak, StreakUnit::Decisions);
        let streak_end = streak.is_some_and(|streak| {
            tally.negative_decisions = if step.raw_reward < 0.0 {
                tally.negative_decisions + 1
            } else {
                0
            };
            tally.negative_decisions >= streak.limit
        });
        let streak_ending = streak.map(|s| s.ending);
        if streak_end && streak_ending == Some(StreakEnding::Unstored) {
            return finish(env, &tally, rules, EndReason::NegativeStreak).map(Some);
        }
        let shaped = match rules.reward_clip {
            Some((low, high)) => step.raw_reward.clamp(low, high),
            None => step.raw_reward,
        } - skip_penalty(env, rules, &mut tally)?;
        tally.shaped_return += shaped;
        let next_state = preprocessor.push(env.observation())?.to_vec();
        let env_terminal = step.terminated && rules.honour_termination;
        let end_reason = end_reason(env, rules, &tally, &step, env_terminal, streak_end);
        let terminal = env_terminal
            || (streak_ending == Some(StreakEnding::Termination)
                && end_reason == Some(EndReason::NegativeStreak));
        controller.observe(Transition {
            state: &state,
            action: decision.action,
            reward: shaped,
            next_state: &next_state,
            terminal,
            episode_end: end_reason.is_some(),
        })?;
        if let Some(reason) = end_reason {
            return finish(env, &tally, rules, reason).map(Some);
        }
        state = next_state;
    }
}

/// The penalty for the tiles the last decision passed without touching (0 unless the rules
/// set one).
fn skip_penalty(env: &CarRacing, rules: &RuleParams, tally: &mut Tally) -> anyhow::Result<f64> {
    let Some(skips) = tally.skips.as_mut() else {
        return Ok(0.0);
    };
    Ok(skips.update(env.visited_tiles()?) as f64 * rules.skipped_tile_penalty)
}

/// Steps the env up to `action_repeat` frames with one action, stopping early when the env
/// reports done (as the seed code's frame-skip loop) or a frame-counted streak runs out;
/// leaves the env's observation that of the last frame.
fn step_decision(
    env: &mut CarRacing,
    rules: &RuleParams,
    action: usize,
    tally: &mut Tally,
    frames: &mut FrameSink<'_>,
) -> anyhow::Result<DecisionStep> {
    let step = hold_action(env, rules, action, tally, frames)?;
    env.observe();
    Ok(step)
}

/// [`step_decision`]'s frames, drawn only for a [`FrameSink`].
fn hold_action(
    env: &mut CarRacing,
    rules: &RuleParams,
    action: usize,
    tally: &mut Tally,
    frames: &mut FrameSink<'_>,
) -> anyhow::Result<DecisionStep> {
    let mut out = DecisionStep {
        raw_reward: 0.0,
        frames: 0,
        terminated: false,
        truncated: false,
        negative_frame_streak_hit: false,
    };
    for _ in 0..rules.action_repeat {
        let step = env.advance(Action::Paper(action))?;
        let (reward, terminated, truncated) = (step.reward, step.terminated, step.truncated);
        out.frames += 1;
        if let Some(sink) = frames.as_deref_mut() {
            sink(env.observe());
        }
        if let Some(streak) = NegativeStreak::counting(rules.negative_streak, StreakUnit::Frames) {
            tally.negative_frames = if reward < 0.0 {
                tally.negative_frames + 1
            } else {
                0
            };
            if tally.negative_frames >= streak.limit {
                out.negative_frame_streak_hit = true;
                return Ok(out);
            }
        }
        out.raw_reward += reward;
        out.terminated |= terminated;
        out.truncated |= truncated;
        if terminated || truncated {
            break;
        }
    }
    Ok(out)
}

/// Why the episode ends after this decision, if it does.
fn end_reason(
    env: &CarRacing,
    rules: &RuleParams,
    tally: &Tally,
    step: &DecisionStep,
    env_terminal: bool,
    streak_end: bool,
) -> Option<EndReason> {
    let total = if rules.reward_clip.is_some() {
        tally.shaped_return
    } else {
        tally.raw_return
    };
    if env_terminal {
        Some(EndReason::Terminated)
    } else if step.truncated {
        Some(EndReason::Truncated)
    } else if streak_end {
        Some(EndReason::NegativeStreak)
    } else if rules.stop_at_total.is_some_and(|floor| total <= floor) {
        Some(EndReason::TotalFloor)
    } else if rules.require_road && !road_visible(env.observation()) {
        Some(EndReason::RoadNotVisible)
    } else {
        None
    }
}

fn finish(
    env: &CarRacing,
    tally: &Tally,
    rules: &RuleParams,
    reason: EndReason,
) -> anyhow::Result<EpisodeOutcome> {
    let info = env.info()?;
    Ok(EpisodeOutcome {
        frames: tally.frames,
        decisions: tally.decisions,
        raw_return: tally.raw_return,
        clipped_return: rules.reward_clip.map(|_| tally.shaped_return),
        tiles_visited: info.tiles_visited as u64,
        total_tiles: info.total_tiles as u64,
        mean_max_q: (tally.decisions > 0).then(|| tally.q_sum / tally.decisions as f64),
        end_reason: reason,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PreprocessMode;
    use kerb_env::EnvOptions;

    /// A scripted driver: always the same paper action, learns nothing.
    struct Always(usize, Vec<(f64, bool, bool)>);

    impl Controller for Always {
        fn decide(&mut self, _: &[u8]) -> anyhow::Result<Decision> {
            Ok(Decision {
                action: self.0,
                max_q: 0.0,
                explored: false,
            })
        }

        fn observe(&mut self, t: Transition<'_>) -> anyhow::Result<()> {
            self.1.push((t.reward, t.terminal, t.episode_end));
            Ok(())
        }
    }

    /// Coasting (paper action 10) on track 0 under `rules`.
    fn coast(
        rules: EpisodeRules,
        max_steps: Option<u32>,
    ) -> (EpisodeOutcome, Vec<(f64, bool, bool)>) {
        let mut env = CarRacing::new(EnvOptions {
            max_episode_steps: max_steps,
            ..EnvOptions::default()
        });
        let mut config = crate::run::Preset::Seed.hyperparameters().agent;
        config.preprocess = PreprocessMode::Seed;
        let mut pre = Preprocessor::new(&config);
        let mut driver = Always(10, Vec::new());
        let params = rules.params(3, true);
        let outcome = play_episode(
            &mut env,
            &mut pre,
            &params,
            0,
            &mut driver,
            &CancelToken::new(),
            None,
        )
        .unwrap()
        .unwrap();
        (outcome, driver.1)
    }

    /// Index of the first decision at which the running total of `rewards` is ≤ −5.
    fn first_floor_crossing(rewards: impl Iterator<Item = f64>) -> Option<usize> {
        let mut total = 0.0;
        rewards.enumerate().find_map(|(i, r)| {
            total += r;
            (total <= -5.0).then_some(i)
        })
    }

    #[test]
    fn seed_train_stops_when_the_clipped_total_reaches_minus_five() {
        // First decision: 2000/319 − 0.3 clipped to +1; then −0.3 each, so the floor is met
        // after about 20 more decisions (exactly where depends on float rounding, as in Python).
        let (outcome, stored) = coast(EpisodeRules::SeedTrain, None);
        assert_eq!(outcome.end_reason, EndReason::TotalFloor);
        assert_eq!(stored.len() as u64, outcome.decisions);
        assert_eq!(outcome.frames, 3 * outcome.decisions);
        assert!((21..=22).contains(&outcome.decisions));
        let crossing = first_floor_crossing(stored.iter().map(|s| s.0)).unwrap();
        assert_eq!(crossing + 1, stored.len());
        assert_eq!(stored[0].0, 1.0);
        assert!((stored[1].0 + 0.3).abs() < 1e-9);
        let expected_raw = 2000.0 / 319.0 - 0.1 * outcome.frames as f64;
        assert!((outcome.raw_return - expected_raw).abs() < 1e-9);
        assert!(stored.iter().all(|&(_, terminal, _)| !terminal));
        assert!(stored.last().unwrap().2 && !stored[0].2);
    }

    #[test]
    fn seed_test_counts_frames_and_raw_rewards() {
        // 2000/319 − 0.1·n ≤ −5 first at n = 113 frames.
        let (outcome, _) = coast(EpisodeRules::SeedTest, None);
        assert_eq!(outcome.frames, 113);
        assert_eq!(outcome.decisions, 113);
        assert_eq!(outcome.end_reason, EndReason::TotalFloor);
        assert_eq!(outcome.clipped_return, None);
    }

    #[test]
    fn standard_runs_to_the_step_limit() {
        let (outcome, stored) = coast(EpisodeRules::Standard, Some(50));
        assert_eq!(outcome.frames, 50);
        assert_eq!(outcome.decisions, 17);
        assert_eq!(outcome.end_reason, EndReason::Truncated);
        // A truncation still bootstraps.
        assert!(!stored.last().unwrap().1 && stored.last().unwrap().2);
    }

    #[test]
    fn kerb_train_gives_up_on_a_lost_car() {
        let (outcome, stored) = coast(EpisodeRules::KerbTrain, None);
        assert_eq!(outcome.decisions, 1 + KERB_TRAIN_PATIENCE);
        assert_eq!(outcome.end_reason, EndReason::NegativeStreak);
        assert_eq!(stored.len() as u64, outcome.decisions);
        // A truncation: the cut decision still bootstraps.
        assert!(stored.iter().all(|&(_, terminal, _)| !terminal));
        assert!(stored.last().unwrap().2);
    }

    #[test]
    fn kerb_train_terminal_cuts_the_same_decision_as_a_termination() {
        let (cut, cut_stored) = coast(EpisodeRules::KerbTrain, None);
        let (outcome, stored) = coast(EpisodeRules::KerbTrainTerminal, None);
        assert_eq!(outcome, cut);
        let (last, rest) = stored.split_last().unwrap();
        assert_eq!(*last, (cut_stored.last().unwrap().0, true, true));
        assert_eq!(rest, &cut_stored[..cut_stored.len() - 1]);
    }

    #[test]
    fn kerb_train_terminal_still_truncates_at_the_step_limit() {
        // 20 frames: the car has not gone 50 decisions without a new tile yet.
        let (outcome, stored) = coast(EpisodeRules::KerbTrainTerminal, Some(20));
        assert_eq!(outcome.end_reason, EndReason::Truncated);
        assert!(!stored.last().unwrap().1 && stored.last().unwrap().2);
        assert_eq!(
            EpisodeRules::KerbTrainTerminal.params(2, true),
            RuleParams {
                negative_streak: Some(kerb_train_streak(StreakEnding::Termination)),
                ..EpisodeRules::KerbTrain.params(2, true)
            }
        );
    }

    #[test]
    fn seed_test_decides_every_frame_whatever_the_training_repeat() {
        let p = EpisodeRules::SeedTest.params(3, true);
        assert_eq!(p.action_repeat, 1);
        let streak = p.negative_streak.unwrap();
        assert_eq!((streak.limit, streak.unit), (300, StreakUnit::Frames));
        assert!(p.honour_termination);
    }

    #[test]
    fn seed_train_ignores_termination_only_behind_the_flag() {
        assert!(!EpisodeRules::SeedTrain.params(3, true).honour_termination);
        assert!(EpisodeRules::SeedTrain.params(3, false).honour_termination);
        assert_eq!(
            EpisodeRules::SeedTrain.params(3, true).reward_clip,
            Some((-10.0, 1.0))
        );
    }

    /// Visited flags of a lap of `n` tiles with `tiles` set.
    fn flags(n: usize, tiles: impl IntoIterator<Item = usize>) -> Vec<bool> {
        let mut visited = vec![false; n];
        for tile in tiles {
            visited[tile] = true;
        }
        visited
    }

    #[test]
    fn driving_the_lap_in_order_skips_nothing() {
        let mut tracker = SkipTracker::new(&flags(20, [0, 1]));
        for front in 2..20 {
            assert_eq!(tracker.update(&flags(20, 0..=front)), 0, "tile {front}");
        }
    }

    #[test]
    fn a_passed_tile_counts_once_and_picking_it_up_later_moves_nothing() {
        let mut tracker = SkipTracker::new(&flags(20, [0, 1]));
        assert_eq!(tracker.update(&flags(20, [0, 1, 2, 3, 4])), 0);
        // Corner cut: 5 and 6 never touched, 7 reached.
        assert_eq!(tracker.update(&flags(20, [0, 1, 2, 3, 4, 7])), 2);
        assert_eq!(tracker.update(&flags(20, [0, 1, 2, 3, 4, 7, 8])), 0);
        // Back for tile 5: behind the front, no new skip, and 6 is not counted again.
        assert_eq!(tracker.update(&flags(20, [0, 1, 2, 3, 4, 5, 7, 8])), 0);
        assert_eq!(tracker.update(&flags(20, [0, 1, 2, 3, 4, 5, 7, 8, 9])), 0);
        // The rest of the lap in order, then tile 6 on the second lap: still nothing.
        let lap: Vec<usize> = (0..20).filter(|&t| t != 6).collect();
        assert_eq!(tracker.update(&flags(20, lap.iter().copied())), 0);
        assert_eq!(tracker.update(&flags(20, 0..20)), 0);
    }

    #[test]
    fn driving_backwards_from_the_start_skips_nothing() {
        let mut tracker = SkipTracker::new(&flags(20, [0, 1]));
        assert_eq!(tracker.update(&flags(20, [0, 1, 19, 18, 17])), 0);
        // Turned round: forward from the start again.
        assert_eq!(tracker.update(&flags(20, [0, 1, 2, 19, 18, 17])), 0);
    }

    #[test]
    fn a_car_moved_down_the_track_has_skipped_the_tiles_between() {
        let mut env = CarRacing::new(EnvOptions::default());
        env.reset(0);
        let mut tracker = SkipTracker::new(env.visited_tiles().unwrap());
        let (start, ahead) = {
            let points = &env.track().unwrap().points;
            (points[0], points[12])
        };
        env.displace_car(ahead.x - start.x, ahead.y - start.y, [0.0, 0.0])
            .unwrap();
        env.advance(Action::Paper(10)).unwrap();
        let visited = env.visited_tiles().unwrap().to_vec();
        let front = (0..visited.len() / 2).rev().find(|&t| visited[t]).unwrap();
        assert!((11..=13).contains(&front), "front {front}");
        let unvisited_between = (1..front).filter(|&t| !visited[t]).count() as u64;
        assert!(unvisited_between >= 8);
        assert_eq!(tracker.update(&visited), unvisited_between);
        assert_eq!(tracker.update(&visited), 0);
    }

    #[test]
    fn rule_names_round_trip_through_serde() {
        for r in [
            EpisodeRules::SeedTrain,
            EpisodeRules::SeedTest,
            EpisodeRules::Standard,
            EpisodeRules::KerbTrain,
            EpisodeRules::KerbTrainTerminal,
        ] {
            let json = serde_json::to_string(&r).unwrap();
            assert_eq!(json, format!("\"{}\"", r.name()));
        }
    }
}
