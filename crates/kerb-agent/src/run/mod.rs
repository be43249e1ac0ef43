//! The loops both the CLI and the service use: episode rules, presets, the training runner and
//! the evaluation runner, and the events they report.

pub mod distil;
pub mod eval;
pub mod events;
pub mod policy;
pub mod presets;
pub mod rules;
pub mod summary;
pub mod train;

pub use eval::{EvalOutcome, EvalRequest, evaluate};
pub use events::{CheckpointKind, CheckpointRecord, EpisodeRecord, RunEvent, RunObserver};
pub use policy::{Policy, PolicyRule};
pub use presets::{ConfigError, Hyperparameters, Preset};
pub use rules::{EndReason, EpisodeRules};
pub use summary::ReturnSummary;
pub use train::{TrainOutcome, TrainRequest, train};

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// A flag a run polls between steps; setting it stops the run at the next step. A training
/// run keeps what its last completed episode boundary saved and nothing of the episode it
/// was in (see [`train`](mod@train)).
#[derive(Clone, Debug, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    /// A token that is not cancelled.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks the run to stop.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// Whether a stop was asked for.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}
