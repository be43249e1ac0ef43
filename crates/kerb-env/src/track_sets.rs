//! Named sets of track seeds: which tracks results are reported on, which a training run
//! chooses its checkpoints on, and which judge a rule chosen on those. The one definition the
//! CLI, the service, the Python package and the docs use.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// A named set of evaluation tracks; episode `i` of an evaluation on a set plays track
/// `first_seed() + i`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub enum TrackSet {
    /// Where results are reported: 100 tracks from 1,000,000, which no choice reads.
    Test,
    /// Where a run chooses its checkpoints: 200 tracks from 2,000,000.
    Validation,
    /// Where rules chosen on validation are judged: 200 tracks from 2,000,300 (validation
    /// tracks that no selection reads).
    Heldout,
}

/// Track seed of the first test track.
pub const TEST_TRACK_SEED: u64 = 1_000_000;
/// Track seed of the first validation track: disjoint from the test tracks for any
/// evaluation of up to 1,000,000 episodes.
pub const VALIDATION_TRACK_SEED: u64 = 2_000_000;
/// Track seed of the first held-out track (the kerb preset's selection reads 200 validation
/// tracks, and one older check the next 100).
pub const HELDOUT_TRACK_SEED: u64 = 2_000_300;

/// A name that is not a track set's.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{0}` is not a track set: test, validation or heldout")]
pub struct TrackSetError(String);

impl TrackSet {
    /// Every set, in the order the docs list them.
    pub const ALL: [TrackSet; 3] = [TrackSet::Test, TrackSet::Validation, TrackSet::Heldout];

    /// The stable name.
    pub fn name(self) -> &'static str {
        match self {
            TrackSet::Test => "test",
            TrackSet::Validation => "validation",
            TrackSet::Heldout => "heldout",
        }
    }

    /// Track seed of the set's first track.
    pub fn first_seed(self) -> u64 {
        match self {
            TrackSet::Test => TEST_TRACK_SEED,
            TrackSet::Validation => VALIDATION_TRACK_SEED,
            TrackSet::Heldout => HELDOUT_TRACK_SEED,
        }
    }

    /// Tracks an evaluation on the set plays unless told otherwise.
    pub fn default_episodes(self) -> u64 {
        match self {
            TrackSet::Test => 100,
            TrackSet::Validation | TrackSet::Heldout => 200,
        }
    }
}

impl fmt::Display for TrackSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TrackSet {
    type Err = TrackSetError;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        TrackSet::ALL
            .into_iter()
            .find(|set| set.name() == name)
            .ok_or_else(|| TrackSetError(name.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_the_sets_do_not_overlap() {
        for set in TrackSet::ALL {
            assert_eq!(set.name().parse::<TrackSet>(), Ok(set));
            assert_eq!(serde_json::to_string(&set).unwrap(), format!("\"{set}\""));
        }
        assert!("Test".parse::<TrackSet>().is_err());
        let span = |s: TrackSet| s.first_seed()..s.first_seed() + s.default_episodes();
        let (validation, heldout) = (span(TrackSet::Validation), span(TrackSet::Heldout));
        assert!(
            validation.end <= heldout.start,
            "held-out tracks are not validation's"
        );
        assert!(span(TrackSet::Test).end <= validation.start);
    }
}
