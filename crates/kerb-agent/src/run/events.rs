//! What a training or evaluation run reports while it works. The CLI prints and writes CSV from
//! these; the service stores them. Field names are stable: they become CSV columns and JSON keys.

use super::rules::EpisodeRules;
use serde::{Deserialize, Serialize};
use serde_with::{DeserializeFromStr, SerializeDisplay};
use std::path::PathBuf;
use strum::{Display, EnumString, IntoStaticStr};

/// One finished episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Episode index, from 0, unique within a run (resumed runs continue the count).
    pub episode: u64,
    /// Track seed of this episode.
    pub seed: u64,
    /// Env frames stepped (`episodic_length`).
    pub steps: u64,
    /// Agent decisions taken (frames / action repeat).
    pub decisions: u64,
    /// Sum of the raw env rewards (`episodic_return`).
    pub episodic_return: f64,
    /// Sum of the clipped decision rewards, for rules that clip (seed-train).
    pub clipped_return: Option<f64>,
    /// Tiles visited.
    pub tiles_visited: u64,
    /// Tiles on the track.
    pub total_tiles: u64,
    /// ε at the end of the episode (`exploration_rate`); 0 for evaluation.
    pub exploration_rate: f64,
    /// Mean TD loss over the episode's gradient steps (`td_loss`), if any were taken.
    pub td_loss: Option<f64>,
    /// Mean of the max Q-value over the episode's decisions (`q_values`).
    pub q_values: Option<f64>,
    /// Total env frames of the run so far, this episode included.
    pub global_step: u64,
    /// Wall time of this episode in seconds.
    pub wall_time_s: f64,
    /// Why the episode ended (e.g. `terminated`, `truncated`, `negative-streak`).
    pub end_reason: String,
}

/// Which checkpoint slot a file fills.
#[derive(Clone, Copy, Debug, PartialEq, Eq, EnumString, IntoStaticStr, Display)]
#[strum(serialize_all = "kebab-case")]
#[derive(SerializeDisplay, DeserializeFromStr)]
pub enum CheckpointKind {
    /// Overwritten after every episode: where a resumed run continues.
    Latest,
    /// Kept every `checkpoint_interval` episodes.
    Periodic,
    /// The best evaluation so far.
    Best,
    /// The one network a `distil-K` policy taught after training (the last file a run
    /// writes).
    Distilled,
}

/// A checkpoint file that was written (atomically: the file is complete when this arrives).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointRecord {
    /// Slot.
    pub kind: CheckpointKind,
    /// Episodes completed when it was written (the next episode index).
    pub episode: u64,
    /// Total env frames at that point.
    pub global_step: u64,
    /// Path of the safetensors file.
    pub path: PathBuf,
    /// Mean evaluation return that made it the best (for `Best`) or that was measured with it.
    pub eval_mean_return: Option<f64>,
}

/// A periodic evaluation during training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvaluationRecord {
    /// Episodes of training completed when it ran.
    pub episode: u64,
    /// Rules it ran under.
    pub rules: EpisodeRules,
    /// Statistics of its returns.
    pub summary: super::summary::ReturnSummary,
}

/// Everything a run reports.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "kebab-case")]
pub enum RunEvent {
    /// An episode finished.
    Episode(EpisodeRecord),
    /// A checkpoint file was written.
    Checkpoint(CheckpointRecord),
    /// A periodic evaluation finished.
    Evaluation(EvaluationRecord),
}

/// Receives a run's events, in order, on the run's own thread. An error stops the run.
pub trait RunObserver {
    /// Called once per event.
    fn on_event(&mut self, event: &RunEvent) -> anyhow::Result<()>;
}

impl<F: FnMut(&RunEvent) -> anyhow::Result<()>> RunObserver for F {
    fn on_event(&mut self, event: &RunEvent) -> anyhow::Result<()> {
        self(event)
    }
}
