//! What an experiment is: arms (a preset and overrides each), the seeds every arm trains on,
//! the evaluation protocol its policies are played under, and a decision written down before
//! any run starts. The same structure is a TOML file for `kerb experiment run` and a JSON body
//! for the service; [`ExperimentSpec::validate`] checks either once, naming the field at fault.
//! An experiment may extend an earlier one with more seeds ([`ExperimentSpec::extend`]): it
//! trains only its own, under the earlier one's arms and protocol, and reports every seed.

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
    /// The earlier experiment this one adds seeds to: its directory, relative to this
    /// experiment's own, for `kerb experiment run`; its id, for the service. An extension
    /// gives no arms, episodes or evaluation (it has the earlier experiment's) and may write a
    /// decision of its own (by default it takes the earlier one's again, on every seed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extends: Option<String>,
    /// Run seeds, each trained by every arm (an extension's: the seeds it adds).
    pub seeds: Vec<u64>,
    /// The seeds of the experiments an extension extends, oldest first, whose runs it reads
    /// from them: filled in by [`ExperimentSpec::extend`], never written by hand.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub extended_seeds: Vec<u64>,
    /// Training episodes of every run (overrides each arm's preset).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes: Option<u64>,
    /// The arms, the first the baseline every other is compared with.
    #[serde(default)]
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

/// The keys of a spec that an extension takes from the experiment it extends.
pub const INHERITED_KEYS: [&str; 4] = ["arms", "episodes", "evaluation", "extended_seeds"];

/// Refuses a spec that extends another and yet gives one of the [`INHERITED_KEYS`]: an
/// extension's runs must train and be played as the earlier experiment's were, or their
/// seeds could not be pooled. `keys` are the spec's top-level keys, as written.
pub fn check_extension_keys<'k>(keys: impl IntoIterator<Item = &'k str>) -> Result<(), SpecError> {
    let keys: Vec<&str> = keys.into_iter().collect();
    if !keys.contains(&"extends") {
        return Ok(());
    }
    match keys.iter().find(|k| INHERITED_KEYS.contains(k)) {
        Some(key) => Err(error(
            *key,
            "an extension has the arms, episodes and evaluation of the experiment it extends; leave them out",
        )),
        None => Ok(()),
    }
}

impl ExperimentSpec {
    /// This spec, which extends `earlier` (itself complete: validated, and extended where it
    /// extends another), made complete: `earlier`'s arms, episodes and evaluation, its
    /// decision unless this spec writes its own, and every seed `earlier` reports as the
    /// extended seeds. Then validated: the new seeds must be new.
    pub fn extend(mut self, earlier: &ExperimentSpec) -> Result<ExperimentSpec, SpecError> {
        self.arms = earlier.arms.clone();
        self.episodes = earlier.episodes;
        self.evaluation = earlier.evaluation.clone();
        self.extended_seeds = earlier.all_seeds();
        if self.decision.is_none() {
            self.decision = earlier.decision.clone();
        }
        self.validate()?;
        Ok(self)
    }

    /// Every seed the experiment reports: those of the experiments it extends, then its own.
    pub fn all_seeds(&self) -> Vec<u64> {
        self.extended_seeds
            .iter()
            .chain(&self.seeds)
            .copied()
            .collect()
    }

    /// Every check an experiment must pass before anything runs; the first failure.
    pub fn validate(&self) -> Result<(), SpecError> {
        check_name("name", &self.name)?;
        if self.seeds.is_empty() || self.seeds.len() > MAX_SEEDS {
            return Err(error("seeds", format!("1 to {MAX_SEEDS} seeds")));
        }
        if self.seeds.iter().collect::<BTreeSet<_>>().len() != self.seeds.len() {
            return Err(error("seeds", "a seed is listed twice"));
        }
        if let Some(seed) = self.seeds.iter().find(|s| self.extended_seeds.contains(s)) {
            return Err(error(
                "seeds",
                format!("seed {seed} is a seed of the experiment this one extends"),
            ));
        }
        if self.all_seeds().len() > MAX_SEEDS {
            return Err(error(
                "seeds",
                format!("at most {MAX_SEEDS} seeds with those of the experiments extended"),
            ));
        }
        if self.extends.is_none() && !self.extended_seeds.is_empty() {
            return Err(error(
                "extended_seeds",
                "only an extension has them, taken from the experiment it extends",
            ));
        }
        if let Some(extends) = &self.extends
            && extends.is_empty()
        {
            return Err(error("extends", "the earlier experiment, not empty"));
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
    /// hyperparameters equal but for the policy's (which only choose among, or distil, a
    /// finished run's checkpoints). Arms that differ only in their rule are compared on the same runs.
    pub fn training_owner<'a>(&'a self, arm: &'a ArmSpec) -> &'a ArmSpec {
        let training = |a: &ArmSpec| {
            self.hyperparameters(a).ok().map(|mut h| {
                h.run = h.run.training_only();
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
    fn arms_that_differ_only_in_their_policy_share_their_runs() {
        let mut json = two_arms();
        json["arms"][1]["set"] = serde_json::json!({"policy": "best"});
        let arms = json["arms"].as_array_mut().unwrap();
        arms.push(serde_json::json!(
            {"name": "C", "preset": "kerb", "set": {"policy": "best", "gamma": 0.9}}
        ));
        arms.push(serde_json::json!(
            {"name": "D", "preset": "kerb", "set": {"policy": "distil-2", "distil_updates": 5}}
        ));
        let s = spec(json);
        let owners: Vec<&str> = s
            .arms
            .iter()
            .map(|a| s.training_owner(a).name.as_str())
            .collect();
        assert_eq!(owners, ["A", "A", "C", "A"]);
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
    fn an_extension_adds_seeds_under_the_earlier_arms_and_protocol() {
        let earlier = spec(two_arms());
        let more =
            spec(serde_json::json!({"name": "more", "extends": "../smoke", "seeds": [2, 3]}));
        let more = more.extend(&earlier).unwrap();
        assert_eq!(
            (&more.arms, more.episodes, &more.evaluation, &more.decision),
            (
                &earlier.arms,
                earlier.episodes,
                &earlier.evaluation,
                &earlier.decision
            )
        );
        assert_eq!(more.all_seeds(), [0, 1, 2, 3]);
        // An extension of the extension reports every seed of the chain.
        let most = spec(
            serde_json::json!({"name": "most", "extends": "x", "seeds": [9],
                                           "decision": {"adopt": "A", "over": "B"}}),
        );
        let most = most.extend(&more).unwrap();
        assert_eq!(most.all_seeds(), [0, 1, 2, 3, 9]);
        assert_eq!(most.decision.unwrap().adopt, "A", "its own decision stands");
    }

    #[test]
    fn an_extension_runs_new_seeds_only_and_changes_nothing_it_inherits() {
        let earlier = spec(two_arms());
        let again = spec(serde_json::json!({"name": "more", "extends": "e", "seeds": [4, 1]}));
        assert_eq!(again.extend(&earlier).unwrap_err().field, "seeds");
        for key in ["arms", "episodes", "evaluation", "extended_seeds"] {
            let keys = ["name", "extends", "seeds", key];
            assert_eq!(check_extension_keys(keys).unwrap_err().field, key);
            // A spec of its own gives them.
            assert_eq!(check_extension_keys(["name", "seeds", key]), Ok(()));
        }
        assert_eq!(
            check_extension_keys(["name", "extends", "seeds", "decision"]),
            Ok(())
        );
        let mut json = two_arms();
        json["extended_seeds"] = serde_json::json!([7]);
        assert_eq!(spec(json).validate().unwrap_err().field, "extended_seeds");
    }

    #[test]
    fn unknown_keys_are_refused() {
        let mut json = two_arms();
        json["arms"][0]["sett"] = serde_json::json!({});
        assert!(serde_json::from_value::<ExperimentSpec>(json).is_err());
    }
}
