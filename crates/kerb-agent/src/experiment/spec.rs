//! What an experiment is: arms (a preset and overrides each), the seeds every arm trains on,
//! the evaluation protocol its policies are played under, and a decision written down before
//! any run starts. The same structure is a TOML file for `kerb experiment run` and a JSON body
//! for the service; [`ExperimentSpec::validate`] checks either once, naming the field at fault.

use crate::run::eval::TrackSet;
use crate::run::{EpisodeRules, Hyperparameters, Preset};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::collections::BTreeSet;
use strum::{Display, EnumString, IntoStaticStr, VariantNames};
use thiserror::Error;

/// The most arms of one experiment.
pub const MAX_ARMS: usize = 16;
/// The most seeds of one experiment.
pub const MAX_SEEDS: usize = 64;
/// The most tracks of one evaluation.
pub const MAX_TRACKS: u64 = 10_000;

/// An experiment: every arm trained on every seed, each run's policy evaluated on every track
/// set of the protocol, the arms compared on the same seeds and tracks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ExperimentSpec {
    /// A name of letters, digits, `-` and `_` (at most 64).
    pub name: String,
    /// Run seeds, each trained by every arm.
    pub seeds: Vec<u64>,
    /// Training episodes of every run (overrides each arm's preset).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes: Option<u64>,
    /// The arms, the first the baseline every other is compared with.
    pub arms: Vec<ArmSpec>,
    /// How each run's policy is evaluated.
    #[serde(default)]
    pub evaluation: EvaluationProtocol,
    /// The decision the experiment takes, written down before its runs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decision: Option<Decision>,
}

/// One arm: a preset with overrides.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ArmSpec {
    /// A name of letters, digits, `-` and `_` (at most 64), unique in the experiment.
    pub name: String,
    /// The starting hyperparameters.
    pub preset: Preset,
    /// Hyperparameter overrides, as `kerb train --set` takes them.
    #[serde(default)]
    pub set: Map<String, Value>,
}

/// The evaluation of every run's policy: greedy episodes on named track sets.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EvaluationProtocol {
    /// The track sets played, each with its track count.
    #[serde(default = "default_tracks")]
    pub tracks: Vec<TrackCount>,
    /// Episode rules (`standard` or `seed-test`).
    #[serde(default = "standard_rules")]
    pub rules: EpisodeRules,
}

/// A track set and how many of its tracks to play.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TrackCount {
    /// The set.
    pub set: TrackSet,
    /// Tracks played, from the set's first (default: the set's own count).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes: Option<u64>,
}

impl TrackCount {
    /// Tracks played.
    pub fn episodes(&self) -> u64 {
        self.episodes.unwrap_or(self.set.default_episodes())
    }
}

fn default_tracks() -> Vec<TrackCount> {
    [TrackSet::Heldout, TrackSet::Test]
        .map(|set| TrackCount {
            set,
            episodes: None,
        })
        .to_vec()
}

fn standard_rules() -> EpisodeRules {
    EpisodeRules::Standard
}

impl Default for EvaluationProtocol {
    fn default() -> Self {
        EvaluationProtocol {
            tracks: default_tracks(),
            rules: standard_rules(),
        }
    }
}

/// "Adopt arm `adopt` over arm `over` if `statistic` of their paired differences (adopt −
/// over) on `tracks` is above `above`."
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Decision {
    /// The arm that would be adopted.
    pub adopt: String,
    /// The arm it would replace.
    pub over: String,
    /// The track set the decision is taken on (default `heldout`: never the test tracks'
    /// business to choose).
    #[serde(default = "heldout")]
    pub tracks: TrackSet,
    /// What is compared with `above`.
    #[serde(default)]
    pub statistic: DecisionStatistic,
    /// The threshold, in points of return.
    #[serde(default)]
    pub above: f64,
}

fn heldout() -> TrackSet {
    TrackSet::Heldout
}

/// The number a decision compares with its threshold.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    Serialize,
    Deserialize,
    JsonSchema,
    EnumString,
    IntoStaticStr,
    Display,
    VariantNames,
)]
#[serde(rename_all = "kebab-case")]
#[strum(serialize_all = "kebab-case")]
pub enum DecisionStatistic {
    /// The mean paired difference over every seed and track.
    #[default]
    MeanDifference,
    /// The lower end of its 95 % paired bootstrap interval.
    IntervalLow,
}

/// A spec that cannot run, with the field named as a path (`arms[1].set.gamma`).
#[derive(Debug, Error, Clone, PartialEq)]
#[error("{field}: {message}")]
pub struct SpecError {
    /// Where in the spec.
    pub field: String,
    /// What is wrong.
    pub message: String,
}

fn error(field: impl Into<String>, message: impl Into<String>) -> SpecError {
    SpecError {
        field: field.into(),
        message: message.into(),
    }
}

/// Checks a name: 1–64 letters, digits, `-` or `_` (names become directory names).
fn check_name(field: &str, name: &str) -> Result<(), SpecError> {
    let ok = (1..=64).contains(&name.len())
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if ok {
        Ok(())
    } else {
        Err(error(field, "1 to 64 letters, digits, `-` or `_`"))
    }
}

impl ExperimentSpec {
    /// Every check an experiment must pass before anything runs; the first failure.
    pub fn validate(&self) -> Result<(), SpecError> {
        check_name("name", &self.name)?;
        if self.seeds.is_empty() || self.seeds.len() > MAX_SEEDS {
            return Err(error("seeds", format!("1 to {MAX_SEEDS} seeds")));
        }
        if self.seeds.iter().collect::<BTreeSet<_>>().len() != self.seeds.len() {
            return Err(error("seeds", "a seed is listed twice"));
        }
        if self.arms.is_empty() || self.arms.len() > MAX_ARMS {
            return Err(error("arms", format!("1 to {MAX_ARMS} arms")));
        }
        let mut names = BTreeSet::new();
        for (i, arm) in self.arms.iter().enumerate() {
            check_name(&format!("arms[{i}].name"), &arm.name)?;
            if !names.insert(arm.name.as_str()) {
                return Err(error(
                    format!("arms[{i}].name"),
                    "another arm has this name",
                ));
            }
            self.hyperparameters(arm)
                .map_err(|e| error(format!("arms[{i}].set.{}", e.field()), e.to_string()))?;
        }
        self.validate_evaluation()?;
        if let Some(decision) = &self.decision {
            self.validate_decision(decision)?;
        }
        Ok(())
    }

    fn validate_evaluation(&self) -> Result<(), SpecError> {
        let protocol = &self.evaluation;
        if protocol.tracks.is_empty() {
            return Err(error("evaluation.tracks", "at least one track set"));
        }
        let mut sets = BTreeSet::new();
        for (i, tracks) in protocol.tracks.iter().enumerate() {
            if !sets.insert(tracks.set) {
                return Err(error(
                    format!("evaluation.tracks[{i}].set"),
                    "the set is listed twice",
                ));
            }
            if !(1..=MAX_TRACKS).contains(&tracks.episodes()) {
                return Err(error(
                    format!("evaluation.tracks[{i}].episodes"),
                    format!("1 to {MAX_TRACKS} tracks"),
                ));
            }
        }
        if !EpisodeRules::EVALUATION.contains(&protocol.rules) {
            return Err(error(
                "evaluation.rules",
                "an evaluation's rules: standard or seed-test",
            ));
        }
        Ok(())
    }

    fn validate_decision(&self, decision: &Decision) -> Result<(), SpecError> {
        for (field, arm) in [("adopt", &decision.adopt), ("over", &decision.over)] {
            if !self.arms.iter().any(|a| &a.name == arm) {
                return Err(error(
                    format!("decision.{field}"),
                    format!("no arm `{arm}`"),
                ));
            }
        }
        if decision.adopt == decision.over {
            return Err(error("decision.over", "an arm is not compared with itself"));
        }
        if !self
            .evaluation
            .tracks
            .iter()
            .any(|t| t.set == decision.tracks)
        {
            return Err(error(
                "decision.tracks",
                format!(
                    "the evaluation does not play the {} tracks",
                    decision.tracks
                ),
            ));
        }
        if !decision.above.is_finite() {
            return Err(error("decision.above", "a finite number"));
        }
        Ok(())
    }

    /// The hyperparameters an arm trains with: its preset, its overrides, the episodes.
    pub fn hyperparameters(
        &self,
        arm: &ArmSpec,
    ) -> Result<Hyperparameters, crate::run::ConfigError> {
        let mut overrides = arm.set.clone();
        if let Some(episodes) = self.episodes {
            overrides.insert("episodes".into(), Value::from(episodes));
        }
        arm.preset.resolve(&overrides)
    }

    /// The arm whose runs `arm` shares: the first arm that trains exactly as `arm` does, its
    /// hyperparameters equal but for the policy rule (which only chooses among a finished
    /// run's checkpoints). Arms that differ only in their rule are compared on the same runs.
    pub fn training_owner<'a>(&'a self, arm: &'a ArmSpec) -> &'a ArmSpec {
        let training = |a: &ArmSpec| {
            self.hyperparameters(a).ok().map(|mut h| {
                h.run.policy = crate::run::PolicyRule::Final;
                h
            })
        };
        let own = training(arm);
        self.arms
            .iter()
            .find(|a| own.is_some() && training(a) == own)
            .unwrap_or(arm)
    }

    /// The arm named `name`.
    pub fn arm(&self, name: &str) -> Option<&ArmSpec> {
        self.arms.iter().find(|a| a.name == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(json: Value) -> ExperimentSpec {
        serde_json::from_value(json).unwrap()
    }

    fn two_arms() -> Value {
        serde_json::json!({
            "name": "smoke",
            "seeds": [0, 1],
            "episodes": 2,
            "arms": [
                {"name": "A", "preset": "kerb"},
                {"name": "B", "preset": "kerb", "set": {"gamma": 0.99}},
            ],
            "decision": {"adopt": "B", "over": "A"},
        })
    }

    #[test]
    fn defaults_are_the_protocol_of_the_results() {
        let s = spec(two_arms());
        assert_eq!(s.validate(), Ok(()));
        let sets: Vec<(TrackSet, u64)> = s
            .evaluation
            .tracks
            .iter()
            .map(|t| (t.set, t.episodes()))
            .collect();
        assert_eq!(sets, [(TrackSet::Heldout, 200), (TrackSet::Test, 100)]);
        let decision = s.decision.as_ref().unwrap();
        assert_eq!(
            (decision.tracks, decision.statistic, decision.above),
            (TrackSet::Heldout, DecisionStatistic::MeanDifference, 0.0)
        );
        assert_eq!(s.hyperparameters(&s.arms[1]).unwrap().agent.gamma, 0.99);
        assert_eq!(s.training_owner(&s.arms[1]).name, "B");
    }

    #[test]
    fn arms_that_differ_only_in_their_policy_rule_share_their_runs() {
        let mut json = two_arms();
        json["arms"][1]["set"] = serde_json::json!({"policy": "best"});
        json["arms"].as_array_mut().unwrap().push(serde_json::json!(
            {"name": "C", "preset": "kerb", "set": {"policy": "best", "gamma": 0.9}}
        ));
        let s = spec(json);
        let owners: Vec<&str> = s
            .arms
            .iter()
            .map(|a| s.training_owner(a).name.as_str())
            .collect();
        assert_eq!(owners, ["A", "A", "C"]);
    }

    #[test]
    fn each_fault_names_its_field() {
        let cases: [(&str, Value, &str); 9] = [
            ("/name", "a b".into(), "name"),
            ("/seeds", serde_json::json!([1, 1]), "seeds"),
            ("/arms/1/name", "A".into(), "arms[1].name"),
            (
                "/arms/1/set",
                serde_json::json!({"gamma": 7}),
                "arms[1].set.gamma",
            ),
            (
                "/arms/1/set",
                serde_json::json!({"nope": 1}),
                "arms[1].set.nope",
            ),
            ("/decision/over", "C".into(), "decision.over"),
            ("/decision/over", "B".into(), "decision.over"),
            ("/decision/adopt", "C".into(), "decision.adopt"),
            ("/episodes", 0.into(), "arms[0].set.episodes"),
        ];
        for (pointer, value, field) in cases {
            let mut json = two_arms();
            *json.pointer_mut(pointer).unwrap() = value;
            let err = spec(json).validate().unwrap_err();
            assert_eq!(err.field, field, "{pointer}: {err}");
        }
        let mut json = two_arms();
        json["evaluation"] = serde_json::json!({"tracks": [{"set": "test", "episodes": 0}]});
        let err = spec(json.clone()).validate().unwrap_err();
        assert_eq!(err.field, "evaluation.tracks[0].episodes");
        json["evaluation"] = serde_json::json!({"tracks": [{"set": "test"}]});
        let err = spec(json).validate().unwrap_err();
        assert_eq!(err.field, "decision.tracks", "{err}");
    }

    #[test]
    fn unknown_keys_are_refused() {
        let mut json = two_arms();
        json["arms"][0]["sett"] = serde_json::json!({});
        assert!(serde_json::from_value::<ExperimentSpec>(json).is_err());
    }
}
