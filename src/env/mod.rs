//! The CarRacing task: Gymnasium's `CarRacing-v3`, seed for seed, on rapier2d physics with a
//! direct 96×96 rasteriser.
//!
//! ```no_run
//! use kerb::env::{Action, CarRacing, EnvOptions};
//! let mut env = CarRacing::new(EnvOptions::default());
//! let first_frame = env.reset(0).to_vec();
//! let step = env.step(Action::Paper(4)).unwrap();
//! println!("{} {} {}", first_frame.len(), step.reward, step.info.tiles_visited);
//! ```

pub mod actions;
pub mod constants;
pub mod picture;
pub mod render;
pub mod rng;
pub mod track;

pub use actions::{Action, ActionError, Controls, PAPER_ACTION_COUNT, PAPER_ACTIONS};
pub use constants::{FRAME_BYTES, STATE_H, STATE_W};

use thiserror::Error;

/// When an episode counts as a finished lap.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LapRule {
    /// The reference behaviour (spec §5.6): the lap check never fires, so an episode ends
    /// only when every tile is visited.
    #[default]
    Reference,
    /// The fixed rule (Gymnasium PR #1670): touching tile 0 with more than
    /// `lap_complete_percent` of the tiles visited finishes the lap.
    Fixed,
}

/// How the environment is built.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvOptions {
    /// Truncate after this many agent steps (Gymnasium's TimeLimit, 1000); `None` for no limit
    /// (the seed code's `.env`).
    pub max_episode_steps: Option<u32>,
    /// Lap completion rule.
    pub lap_rule: LapRule,
    /// Visited fraction the fixed lap rule needs.
    pub lap_complete_percent: f64,
    /// Render the observation every step (turn off for physics-only rollouts).
    pub render_observation: bool,
}

impl Default for EnvOptions {
    fn default() -> Self {
        EnvOptions {
            max_episode_steps: Some(constants::MAX_EPISODE_STEPS),
            lap_rule: LapRule::Reference,
            lap_complete_percent: constants::LAP_COMPLETE_PERCENT,
            render_observation: true,
        }
    }
}

/// What `step` reports besides the observation and reward.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StepInfo {
    /// Tiles visited so far this episode (2 right after reset).
    pub tiles_visited: usize,
    /// Tiles on this track (N).
    pub total_tiles: usize,
    /// |hull linear velocity| in units/s.
    pub speed: f64,
    /// True when no wheel touches a road tile.
    pub on_grass: bool,
    /// Agent steps taken this episode.
    pub steps: u32,
    /// On termination: whether the lap was finished (false when the car left the playfield).
    pub lap_finished: Option<bool>,
}

/// One step's outcome. The observation borrows the env's frame buffer.
#[derive(Debug)]
pub struct Step<'a> {
    /// The 96×96 RGB frame after this step (H×W×3).
    pub observation: &'a [u8],
    /// This step's reward.
    pub reward: f64,
    /// Every tile visited (or lap finished), or the car left the playfield.
    pub terminated: bool,
    /// The step limit was reached.
    pub truncated: bool,
    /// Counters and car state.
    pub info: StepInfo,
}

/// Errors from the environment's API.
#[derive(Debug, Error, PartialEq)]
pub enum EnvError {
    /// The action was refused.
    #[error(transparent)]
    Action(#[from] ActionError),
    /// `step` was called before the first `reset`.
    #[error("step called before reset")]
    NotReset,
}

/// The CarRacing environment. Cheap to create and `Send`, so each worker thread can own one.
pub struct CarRacing {
    options: EnvOptions,
}

impl CarRacing {
    /// Creates an environment; call [`CarRacing::reset`] before stepping.
    pub fn new(options: EnvOptions) -> Self {
        CarRacing { options }
    }

    /// The options it was built with.
    pub fn options(&self) -> &EnvOptions {
        &self.options
    }

    /// Starts an episode on the track of `seed` (the same track as Gymnasium's
    /// `reset(seed=seed)`) and returns the first observation.
    pub fn reset(&mut self, seed: u64) -> &[u8] {
        let _ = seed;
        todo!("reset")
    }

    /// Advances one physics step (1/50 s) with the given action.
    pub fn step(&mut self, action: Action) -> Result<Step<'_>, EnvError> {
        let _ = action;
        todo!("step")
    }
}
