//! Episode rules: how decisions map to env frames, how rewards are shaped, and when an episode
//! ends. Each rule set is named and defined once here.

use serde::{Deserialize, Serialize};

/// A named set of episode rules.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EpisodeRules {
    /// The seed code's training loop: action held 3 frames with rewards summed; 100 negative
    /// decisions in a row end it; decision rewards clipped to [−10, +1]; ends when the clipped
    /// total drops to −5 or no road is visible; env termination ignored (behind a flag).
    SeedTrain,
    /// The seed code's test loop: one frame per decision, raw rewards; ends after 300
    /// consecutive negative frames, on env termination, or when the total reaches −5.
    SeedTest,
    /// The full Gymnasium episode: until terminated or truncated at the step limit.
    Standard,
}

impl EpisodeRules {
    /// The stable name used in configs, CSV and the API.
    pub fn name(self) -> &'static str {
        match self {
            EpisodeRules::SeedTrain => "seed-train",
            EpisodeRules::SeedTest => "seed-test",
            EpisodeRules::Standard => "standard",
        }
    }
}
