//! The agent's hyperparameters, one documented field each, named as in CleanRL/SB3 where a
//! name exists there.

use serde::{Deserialize, Serialize};
use serde_with::{DeserializeFromStr, SerializeDisplay};
use strum::{Display, EnumString, IntoStaticStr};

/// What the network sees of a frame (see `preprocess`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, EnumString, IntoStaticStr, Display)]
#[strum(serialize_all = "kebab-case")]
#[derive(SerializeDisplay, DeserializeFromStr)]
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
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossReduction {
    /// Standard DQN: the loss of the taken action only, averaged over the batch.
    TakenAction,
    /// The seed code's Keras `fit` on a full target vector: averaged over all 12 outputs, of
    /// which 11 have zero error (the taken action's gradient is scaled by 1/12).
    AllOutputs,
}

/// How a batch is drawn from the replay buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReplaySampling {
    /// Uniform with replacement.
    Uniform,
    /// The seed code's: without replacement, probability proportional to recency rank.
    RecencyWeighted,
}

/// How ε falls over training steps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ExplorationSchedule {
    /// ε ← ε·`exploration_decay` after every training step while above the final value (seed).
    Multiplicative,
    /// Linear from the initial to the final value over `exploration_steps` decisions.
    Linear,
}

/// The unit of `target_update_interval`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TargetUpdateUnit {
    /// Sync at the end of every episode whose index is a multiple of the interval (seed).
    Episodes,
    /// Sync every `target_update_interval` gradient steps.
    Steps,
}

/// How the target network starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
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
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentConfig {
    /// Frame preprocessing mode.
    pub preprocess: PreprocessMode,
    /// For `gray`: crop to the top 84 rows.
    pub gray_crop: bool,
    /// Frames stacked as channels (1 = no stacking).
    pub frame_stack: usize,
    /// Adam learning rate (`learning_rate`); the starting rate when it decays.
    pub learning_rate: f64,
    /// Rate reached by a linear decay over `learning_rate_decay_steps` gradient steps and kept
    /// after (SB3's `learning_rate` schedule, linear); none for a constant rate.
    #[serde(default)]
    pub learning_rate_final: Option<f64>,
    /// Gradient steps over which the rate decays to `learning_rate_final`.
    #[serde(default)]
    pub learning_rate_decay_steps: u64,
    /// Adam ε (Keras 1e-7, PyTorch 1e-8).
    pub adam_epsilon: f64,
    /// Discount factor (`gamma`).
    pub gamma: f64,
    /// Transitions per gradient step (`batch_size`).
    pub batch_size: usize,
    /// Replay capacity in transitions (`buffer_size`).
    pub buffer_size: usize,
    /// Updates begin once the buffer holds more than this many transitions (`learning_starts`).
    pub learning_starts: usize,
    /// Decisions between gradient steps (`train_frequency`).
    pub train_frequency: usize,
    /// Multi-step return length (1 = one-step TD).
    pub n_step: usize,
    /// Target sync period (`target_update_interval`), in `target_update_unit`s.
    pub target_update_interval: u64,
    /// Unit of the target sync period.
    pub target_update_unit: TargetUpdateUnit,
    /// Target network initialisation.
    pub target_init: TargetInit,
    /// Huber loss reduction.
    pub loss_reduction: LossReduction,
    /// Replay sampling scheme.
    pub replay_sampling: ReplaySampling,
    /// Global gradient-norm clip (`max_grad_norm`); none if absent.
    pub max_grad_norm: Option<f64>,
    /// ε schedule shape.
    pub exploration_schedule: ExplorationSchedule,
    /// Starting ε (`exploration_initial_eps`).
    pub exploration_initial_eps: f64,
    /// Final ε (`exploration_final_eps`).
    pub exploration_final_eps: f64,
    /// Per-training-step factor of the multiplicative schedule.
    pub exploration_decay: f64,
    /// Decisions over which the linear schedule reaches its final value.
    pub exploration_steps: u64,
}
