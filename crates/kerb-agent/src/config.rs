//! The agent's hyperparameters, one documented field each, named as in CleanRL/SB3 where a
//! name exists there.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_with::{DeserializeFromStr, SerializeDisplay};
use strum::{Display, EnumString, IntoStaticStr, VariantNames};

/// The largest `batch_size` and the smallest `buffer_size`: a batch drawn without
/// replacement always fits the buffer, so no pair of values in range is refused.
pub const MAX_BATCH: usize = 512;

/// The most parts a gradient step's batch may be split into ([`AgentConfig::update_shards`]).
pub const MAX_UPDATE_SHARDS: usize = 8;

/// The largest `augment_shift`: the offsets are drawn as bytes.
pub const MAX_AUGMENT_SHIFT: usize = 16;

/// serde's default for `target_update_tau`, a copy (configs written before it existed).
fn full_sync() -> f64 {
    1.0
}

/// serde's default for `update_shards` (configs written before it existed).
fn one() -> usize {
    1
}

/// What the network sees of a frame (see `preprocess`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, EnumString, IntoStaticStr, Display)]
#[strum(serialize_all = "kebab-case")]
#[derive(VariantNames, SerializeDisplay, DeserializeFromStr)]
pub enum PreprocessMode {
    /// The seed code's input: the full 96×96 frame through OpenCV's BGR→gray applied to RGB
    /// (0.114·R + 0.587·G + 0.299·B), divided by 255.
    Seed,
    /// The paper's described pipeline: the top 81 rows, road mask [100,150] on all channels.
    Paper,
    /// Standard luminance (0.299·R + 0.587·G + 0.114·B) / 255, optionally cropped to the top 84
    /// rows (drops the indicator bar).
    Gray,
}

/// Which outputs the Huber loss averages over.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum LossReduction {
    /// Standard DQN: the loss of the taken action only, averaged over the batch.
    TakenAction,
    /// The seed code's Keras `fit` on a full target vector: averaged over all 12 outputs, of
    /// which 11 have zero error (the taken action's gradient is scaled by 1/12).
    AllOutputs,
}

/// How a batch is drawn from the replay buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum ReplaySampling {
    /// Uniform with replacement.
    Uniform,
    /// The seed code's: without replacement, probability proportional to recency rank.
    RecencyWeighted,
}

/// How ε falls over training steps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum ExplorationSchedule {
    /// ε ← ε·`exploration_decay` after every training step while above the final value (seed).
    Multiplicative,
    /// Linear from the initial to the final value over `exploration_steps` decisions.
    Linear,
}

/// The unit of `target_update_interval`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum TargetUpdateUnit {
    /// Sync at the end of every episode whose index is a multiple of the interval (seed).
    Episodes,
    /// Sync every `target_update_interval` gradient steps.
    Steps,
}

/// How the target network starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum TargetInit {
    /// A copy of the online network.
    Copy,
    /// Its own random weights until the first sync (the seed code's `clone_model`).
    Random,
}

/// Everything the learner needs to know.
/// Unknown keys are caught by `run::presets`, which flattens this struct into the full
/// hyperparameter set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct AgentConfig {
    /// Frame preprocessing mode.
    pub preprocess: PreprocessMode,
    /// For `gray`: crop to the top 84 rows.
    pub gray_crop: bool,
    /// Frames stacked as channels (1 = no stacking).
    #[schemars(range(min = 1, max = 8))]
    pub frame_stack: usize,
    /// Adam learning rate (`learning_rate`); the starting rate when it decays.
    #[schemars(range(min = 1e-8, max = 1.0))]
    pub learning_rate: f64,
    /// Rate reached by a linear decay over `learning_rate_decay_steps` gradient steps (from
    /// `learning_rate_decay_start`) and kept after (SB3's `learning_rate` schedule, linear);
    /// none for a constant rate.
    #[serde(default)]
    #[schemars(range(min = 1e-10, max = 1.0))]
    pub learning_rate_final: Option<f64>,
    /// Gradient steps over which the rate decays to `learning_rate_final` (0: the final rate
    /// from the first step).
    #[serde(default)]
    #[schemars(range(min = 0, max = 1_000_000_000))]
    pub learning_rate_decay_steps: u64,
    /// Gradient steps the rate holds at `learning_rate` before its decay begins (0, the
    /// default: from the first step; optax's `transition_begin`), so a run can keep its
    /// starting rate through the learning and lower it late only.
    #[serde(default)]
    #[schemars(range(min = 0, max = 1_000_000_000))]
    pub learning_rate_decay_start: u64,
    /// Adam ε (Keras 1e-7, PyTorch 1e-8).
    #[schemars(range(min = 1e-12, max = 1.0))]
    pub adam_epsilon: f64,
    /// Discount factor (`gamma`).
    #[schemars(range(min = 0.0, max = 1.0))]
    pub gamma: f64,
    /// Transitions per gradient step (`batch_size`), at most [`MAX_BATCH`].
    #[schemars(range(min = 1, max = MAX_BATCH))]
    pub batch_size: usize,
    /// Replay capacity in transitions (`buffer_size`), at least [`MAX_BATCH`], so every batch
    /// fits every buffer.
    #[schemars(range(min = MAX_BATCH, max = 2_000_000))]
    pub buffer_size: usize,
    /// Updates begin once the buffer holds more than this many transitions (`learning_starts`).
    #[schemars(range(min = 0, max = 2_000_000))]
    pub learning_starts: usize,
    /// Parts the batch of a gradient step is split into: each part's gradient is computed on
    /// its own (up to one thread each) and the parts are summed in order. The arithmetic
    /// depends on this number alone, never on how many threads run it, so a run gives the same
    /// bits on one core or many. 1 (the default, and the seed code's arithmetic): the whole
    /// batch in one pass.
    #[serde(default = "one")]
    #[schemars(range(min = 1, max = MAX_UPDATE_SHARDS))]
    pub update_shards: usize,
    /// Decisions between gradient steps (`train_frequency`).
    #[schemars(range(min = 1, max = 10_000))]
    pub train_frequency: usize,
    /// Pixels a replayed state may move on each axis (`augment_shift`): each state and next
    /// state of a drawn batch is padded by this many pixels repeating its edge and cropped
    /// back at a random offset (DrQ's random shift). 0 (the default, and the seed code): the
    /// states as stored.
    #[serde(default)]
    #[schemars(range(max = MAX_AUGMENT_SHIFT))]
    pub augment_shift: usize,
    /// Multi-step return length (1 = one-step TD).
    #[schemars(range(min = 1, max = 20))]
    pub n_step: usize,
    /// Target sync period (`target_update_interval`), in `target_update_unit`s.
    #[schemars(range(min = 1, max = 10_000_000))]
    pub target_update_interval: u64,
    /// Unit of the target sync period.
    pub target_update_unit: TargetUpdateUnit,
    /// How far each target sync moves the target toward the online network
    /// (`target_update_tau`): 1 (the default, and the seed code) copies it; below 1 is a
    /// Polyak average, target ← target + τ·(online − target).
    #[serde(default = "full_sync")]
    #[schemars(range(min = 1e-6, max = 1.0))]
    pub target_update_tau: f64,
    /// Target network initialisation.
    pub target_init: TargetInit,
    /// Huber loss reduction.
    pub loss_reduction: LossReduction,
    /// Replay sampling scheme.
    pub replay_sampling: ReplaySampling,
    /// Global gradient-norm clip (`max_grad_norm`); none if absent.
    #[schemars(range(min = 1e-6, max = 1e6))]
    pub max_grad_norm: Option<f64>,
    /// ε schedule shape.
    pub exploration_schedule: ExplorationSchedule,
    /// Starting ε (`exploration_initial_eps`).
    #[schemars(range(min = 0.0, max = 1.0))]
    pub exploration_initial_eps: f64,
    /// Final ε (`exploration_final_eps`). Above the initial value the linear schedule raises
    /// ε to it; the multiplicative one only lowers ε, so ε then stays at the initial value.
    #[schemars(range(min = 0.0, max = 1.0))]
    pub exploration_final_eps: f64,
    /// Per-training-step factor of the multiplicative schedule.
    #[schemars(range(min = 0.0, max = 1.0))]
    pub exploration_decay: f64,
    /// Decisions over which the linear schedule reaches its final value.
    #[schemars(range(min = 1, max = 1_000_000_000))]
    pub exploration_steps: u64,
}
