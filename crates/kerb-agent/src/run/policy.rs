//! A run's policy: the checkpoints a finished run plays, chosen by its preset's rule from its
//! in-training validations, and recorded as `policy.json` beside its checkpoints. This is the
//! one place that ranks a run's checkpoints; the training loop's `best` slot, the CLI, the
//! service and experiments all take their choice from it.

use super::train::checkpoint_dir;
use anyhow::Context;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_with::{DeserializeFromStr, SerializeDisplay};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use thiserror::Error;

/// The file a finished run records its policy in, in its run directory.
pub const POLICY_FILE: &str = "policy.json";

/// The most checkpoints a `top-K` policy plays together.
pub const MAX_POLICY_MEMBERS: usize = 16;

/// How a finished run chooses the checkpoints it plays. A hyperparameter set recorded without
/// one (before runs had policies) means `best`, the checkpoint such runs handed out.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, SerializeDisplay, DeserializeFromStr)]
pub enum PolicyRule {
    /// The last checkpoint (`latest`): for runs that validate nothing, as the seed code's.
    Final,
    /// The checkpoint with the highest validation mean (`best`; the first of equals).
    #[default]
    Best,
    /// The K checkpoints with the highest validation means, played greedy on the mean of
    /// their Q-values (written `top-K`; ties go to the earlier checkpoint).
    TopK(usize),
    /// One network taught by the `top-K` checkpoints after the run has trained (written
    /// `distil-K`; see [`crate::run::distil`]): played alone, it costs one network's forward
    /// pass per decision where `top-K` costs K.
    Distil(usize),
}

/// A policy rule that does not parse.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
#[error(
    "`{0}` is not a policy rule: final, best, top-K or distil-K with K from 2 to {MAX_POLICY_MEMBERS}"
)]
pub struct PolicyRuleError(String);

impl fmt::Display for PolicyRule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PolicyRule::Final => f.write_str("final"),
            PolicyRule::Best => f.write_str("best"),
            PolicyRule::TopK(k) => write!(f, "top-{k}"),
            PolicyRule::Distil(k) => write!(f, "distil-{k}"),
        }
    }
}

impl FromStr for PolicyRule {
    type Err = PolicyRuleError;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        let members = |prefix: &str| {
            name.strip_prefix(prefix)
                .and_then(|k| k.parse::<usize>().ok())
                .filter(|k| (2..=MAX_POLICY_MEMBERS).contains(k))
        };
        match name {
            "final" => Ok(PolicyRule::Final),
            "best" => Ok(PolicyRule::Best),
            _ => members("top-")
                .map(PolicyRule::TopK)
                .or_else(|| members("distil-").map(PolicyRule::Distil))
                .ok_or_else(|| PolicyRuleError(name.to_string())),
        }
    }
}

impl JsonSchema for PolicyRule {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "PolicyRule".into()
    }

    fn json_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
        schemars::json_schema!({
            "type": "string",
            "pattern": "^(final|best|(top|distil)-([2-9]|1[0-6]))$",
        })
    }
}

/// One in-training validation: the episodes trained before it and its mean return.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Validation {
    /// Training episodes completed when it ran (the checkpoint it measured).
    pub episode: u64,
    /// Mean return over the validation tracks.
    pub mean: f64,
}

/// One checkpoint a policy plays.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PolicyMember {
    /// Training episodes behind the checkpoint.
    pub episode: u64,
    /// The checkpoint's slot in the run: `best`, `latest` or `episode_N`.
    pub checkpoint: String,
    /// Its validation mean (none for the `final` rule's `latest`, which need not be validated).
    pub validation_mean: Option<f64>,
}

/// What a finished run plays: its rule and the checkpoints the rule chose, first the one with
/// the highest validation mean.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Policy {
    /// The rule that chose the members.
    pub rule: PolicyRule,
    /// The chosen checkpoints (at least one).
    pub members: Vec<PolicyMember>,
    /// For `distil-K`, the checkpoints that taught its one member (empty for other rules).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub teachers: Vec<PolicyMember>,
}

impl PolicyRule {
    /// The policy this rule chooses from a run's validations, in the order they ran, for a run
    /// that stopped after `episodes_done` episodes; none for `distil-K`, whose policy is a
    /// network made after training ([`crate::run::distil`]), not a choice among checkpoints.
    pub fn choose(self, validations: &[Validation], episodes_done: u64) -> Option<Policy> {
        let members = match self {
            PolicyRule::Distil(_) => return None,
            rule => rule.ranked_members(validations, episodes_done),
        };
        Some(Policy {
            rule: self,
            members,
            teachers: Vec::new(),
        })
    }

    /// The checkpoints this rule ranks first among a run's validations: those it plays, or
    /// for `distil-K` those that teach (the `top-K`). With no validation at all every rule
    /// falls back to the `latest` checkpoint; with fewer than K, all of them.
    pub fn ranked_members(
        self,
        validations: &[Validation],
        episodes_done: u64,
    ) -> Vec<PolicyMember> {
        let ranked = rank(validations);
        match (self, ranked.as_slice()) {
            (PolicyRule::Final, _) | (_, []) => vec![PolicyMember {
                episode: episodes_done,
                checkpoint: "latest".into(),
                validation_mean: None,
            }],
            (PolicyRule::Best, [first, ..]) => vec![PolicyMember {
                episode: first.episode,
                checkpoint: "best".into(),
                validation_mean: Some(first.mean),
            }],
            (PolicyRule::TopK(k) | PolicyRule::Distil(k), ranked) => ranked
                .iter()
                .take(k)
                .map(|v| PolicyMember {
                    episode: v.episode,
                    checkpoint: periodic_slot(v.episode),
                    validation_mean: Some(v.mean),
                })
                .collect(),
        }
    }

    /// Whether the rule plays or teaches from periodic checkpoints, so a run keeps one at
    /// every validation.
    pub fn needs_periodic_checkpoints(self) -> bool {
        matches!(self, PolicyRule::TopK(_) | PolicyRule::Distil(_))
    }
}

/// Validations from the highest mean down; equal means keep their order (the earlier first),
/// as the training loop keeps the first of equals as its `best`.
pub fn rank(validations: &[Validation]) -> Vec<Validation> {
    let mut ranked = validations.to_vec();
    ranked.sort_by(|a, b| b.mean.total_cmp(&a.mean));
    ranked
}

/// The slot name of the periodic checkpoint after `episode` episodes.
pub fn periodic_slot(episode: u64) -> String {
    format!("episode_{episode}")
}

/// The file of checkpoint slot `slot` (`best`, `latest`, `episode_N`, `distil-K-N`) in run
/// directory `run_dir`.
pub fn slot_path(run_dir: &Path, slot: &str) -> PathBuf {
    checkpoint_dir(run_dir).join(format!("{slot}.safetensors"))
}

impl Policy {
    /// The members' checkpoint files in run directory `run_dir`, first member first.
    pub fn checkpoint_paths(&self, run_dir: &Path) -> Vec<PathBuf> {
        self.members
            .iter()
            .map(|m| slot_path(run_dir, &m.checkpoint))
            .collect()
    }

    /// Writes `run_dir/policy.json` atomically (a kill leaves the old file or the new one).
    pub fn write(&self, run_dir: &Path) -> anyhow::Result<()> {
        let path = run_dir.join(POLICY_FILE);
        crate::checkpoint::write_atomically(&path, &serde_json::to_vec_pretty(self)?)
            .with_context(|| format!("Failed to write {}", path.display()))
    }

    /// Reads the policy a finished run recorded in `run_dir`.
    pub fn read(run_dir: &Path) -> anyhow::Result<Policy> {
        let path = run_dir.join(POLICY_FILE);
        let bytes = std::fs::read(&path).with_context(|| {
            format!(
                "Failed to read {} (a run records its policy when it finishes)",
                path.display()
            )
        })?;
        serde_json::from_slice(&bytes)
            .with_context(|| format!("{} is not a kerb policy", path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn validations(means: &[(u64, f64)]) -> Vec<Validation> {
        means
            .iter()
            .map(|&(episode, mean)| Validation { episode, mean })
            .collect()
    }

    #[test]
    fn rules_have_one_spelling_each() {
        for rule in [
            PolicyRule::Final,
            PolicyRule::Best,
            PolicyRule::TopK(3),
            PolicyRule::Distil(16),
        ] {
            assert_eq!(rule.to_string().parse::<PolicyRule>(), Ok(rule));
        }
        for bad in [
            "top-1", "top-17", "top-", "top-x", "Best", "", "distil-1", "distil",
        ] {
            assert!(bad.parse::<PolicyRule>().is_err(), "{bad}");
        }
    }

    #[test]
    fn top_k_takes_the_highest_means_and_the_earlier_of_equals() {
        let v = validations(&[
            (50, 10.0),
            (100, 30.0),
            (150, 20.0),
            (200, 30.0),
            (250, 5.0),
        ]);
        let policy = PolicyRule::TopK(3).choose(&v, 260).unwrap();
        let episodes: Vec<u64> = policy.members.iter().map(|m| m.episode).collect();
        assert_eq!(episodes, [100, 200, 150]);
        assert_eq!(policy.members[0].checkpoint, "episode_100");
        assert_eq!(policy.members[2].validation_mean, Some(20.0));
        let best = PolicyRule::Best.choose(&v, 260).unwrap();
        assert_eq!(best.members.len(), 1);
        assert_eq!(
            (best.members[0].episode, best.members[0].checkpoint.as_str()),
            (100, "best")
        );
    }

    #[test]
    fn without_validations_every_rule_plays_the_latest_checkpoint() {
        for rule in [PolicyRule::Final, PolicyRule::Best, PolicyRule::TopK(3)] {
            let policy = rule.choose(&[], 7).unwrap();
            assert_eq!(
                policy.members,
                [PolicyMember {
                    episode: 7,
                    checkpoint: "latest".into(),
                    validation_mean: None
                }]
            );
        }
        let few = PolicyRule::TopK(3)
            .choose(&validations(&[(2, 1.0), (4, 3.0)]), 5)
            .unwrap();
        assert_eq!(few.members.len(), 2);
    }

    #[test]
    fn a_policy_file_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let policy = PolicyRule::TopK(2)
            .choose(&validations(&[(1, 1.0), (2, 2.0)]), 2)
            .unwrap();
        policy.write(dir.path()).unwrap();
        assert_eq!(Policy::read(dir.path()).unwrap(), policy);
        let paths = policy.checkpoint_paths(dir.path());
        assert!(paths[0].ends_with("checkpoints/episode_2.safetensors"));
        assert!(Policy::read(&dir.path().join("missing")).is_err());
    }
}
