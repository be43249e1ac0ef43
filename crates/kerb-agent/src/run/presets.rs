//! The hyperparameter set and its presets: `seed` (the seed code exactly), `paper` (what the
//! paper describes) and `kerb` (our best configuration). Overrides are applied by key, checked
//! against the known keys, and every value is range-checked with its field named.

use super::eval::{DEFAULT_EVAL_EPISODES, TEST_TRACK_SEED, VALIDATION_TRACK_SEED};
use super::rules::EpisodeRules;
use crate::config::{
    AgentConfig, ExplorationSchedule, LossReduction, PreprocessMode, ReplaySampling, TargetInit,
    TargetUpdateUnit,
};
use kerb_env::LapRule;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use serde_with::{DeserializeFromStr, SerializeDisplay};
use strum::{Display, EnumString, IntoStaticStr, VariantNames};
use thiserror::Error;

/// The longest hold of one action, in env frames, that training or evaluation accepts.
pub const MAX_ACTION_REPEAT: usize = 16;

/// A named starting configuration. The default, `seed`, is what `kerb train` and a train job
/// that names none use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, EnumString, IntoStaticStr, Display)]
#[strum(serialize_all = "kebab-case")]
#[derive(VariantNames, SerializeDisplay, DeserializeFromStr)]
pub enum Preset {
    /// The seed code's hyperparameters and quirks, exactly.
    #[default]
    Seed,
    /// The pipeline the paper describes (road-mask input, standard DQN loss, copied target).
    Paper,
    /// kerb's own best configuration for this network class.
    Kerb,
}

/// The run-level settings: episodes, rules, env options, checkpoints and evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunConfig {
    /// Training episodes.
    pub episodes: u64,
    /// Rules of training episodes.
    pub train_rules: EpisodeRules,
    /// Env frames per decision (the action is repeated; rewards are summed).
    pub action_repeat: usize,
    /// Env frames per decision in `standard` evaluation episodes (`None`: `action_repeat`).
    /// The learnt values carry over to a shorter hold: the `kerb` preset trains at 2 frames
    /// and scores higher deciding every frame (docs/RESULTS.md).
    #[serde(default)]
    pub eval_action_repeat: Option<usize>,
    /// Ignore the env's own termination in training, as the seed code's `done` bug did.
    pub ignore_env_termination: bool,
    /// Env step limit (`None`: none, as the seed code's unwrapped env).
    pub max_episode_steps: Option<u32>,
    /// Lap completion rule of the env.
    pub lap_rule: LapRule,
    /// Keep a periodic checkpoint every this many episodes (the latest is kept after each).
    pub checkpoint_interval: u64,
    /// Evaluate every this many training episodes (0: never).
    pub eval_interval: u64,
    /// Episodes per evaluation.
    pub eval_episodes: u64,
    /// Rules of evaluation episodes.
    pub eval_rules: EpisodeRules,
    /// Track seed of the first evaluation episode; episode i uses `eval_seed + i`.
    pub eval_seed: u64,
}

/// The complete, resolved hyperparameter set of a run (flat: every key at the top level).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hyperparameters {
    /// Learner settings.
    #[serde(flatten)]
    pub agent: AgentConfig,
    /// Run settings.
    #[serde(flatten)]
    pub run: RunConfig,
}

/// A bad hyperparameter, with the field named.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ConfigError {
    /// The key is not a hyperparameter.
    #[error("unknown hyperparameter `{field}`")]
    UnknownField {
        /// The key given.
        field: String,
    },
    /// The value has the wrong type or is out of range.
    #[error("invalid value for `{field}`: {message}")]
    InvalidValue {
        /// The key.
        field: String,
        /// What is wrong.
        message: String,
    },
}

impl ConfigError {
    /// The field the error is about.
    pub fn field(&self) -> &str {
        match self {
            ConfigError::UnknownField { field } | ConfigError::InvalidValue { field, .. } => field,
        }
    }
}

fn invalid(field: &str, message: impl Into<String>) -> ConfigError {
    ConfigError::InvalidValue {
        field: field.to_string(),
        message: message.into(),
    }
}

impl Preset {
    /// The stable name.
    pub fn name(self) -> &'static str {
        self.into()
    }

    /// The preset's full hyperparameter set.
    pub fn hyperparameters(self) -> Hyperparameters {
        match self {
            Preset::Seed => seed(),
            Preset::Paper => paper(),
            Preset::Kerb => kerb(),
        }
    }

    /// The preset with `overrides` applied key by key, then validated.
    pub fn resolve(self, overrides: &Map<String, Value>) -> Result<Hyperparameters, ConfigError> {
        self.hyperparameters().with_overrides(overrides)
    }
}

fn seed() -> Hyperparameters {
    Hyperparameters {
        agent: AgentConfig {
            preprocess: PreprocessMode::Seed,
            gray_crop: false,
            frame_stack: 1,
            learning_rate: 3e-4,
            learning_rate_final: None,
            learning_rate_decay_steps: 0,
            adam_epsilon: 1e-7,
            gamma: 0.99,
            batch_size: 10,
            buffer_size: 10_000,
            learning_starts: 10,
            train_frequency: 1,
            n_step: 1,
            target_update_interval: 5,
            target_update_unit: TargetUpdateUnit::Episodes,
            target_init: TargetInit::Random,
            loss_reduction: LossReduction::AllOutputs,
            replay_sampling: ReplaySampling::RecencyWeighted,
            max_grad_norm: None,
            exploration_schedule: ExplorationSchedule::Multiplicative,
            exploration_initial_eps: 1.0,
            exploration_final_eps: 0.05,
            exploration_decay: 0.9999,
            exploration_steps: 30_000,
        },
        run: RunConfig {
            episodes: 1500,
            train_rules: EpisodeRules::SeedTrain,
            action_repeat: 3,
            eval_action_repeat: None,
            ignore_env_termination: true,
            max_episode_steps: None,
            lap_rule: LapRule::Reference,
            checkpoint_interval: 100,
            eval_interval: 0,
            eval_episodes: DEFAULT_EVAL_EPISODES,
            eval_rules: EpisodeRules::SeedTest,
            eval_seed: TEST_TRACK_SEED,
        },
    }
}

fn paper() -> Hyperparameters {
    let mut h = seed();
    h.agent.preprocess = PreprocessMode::Paper;
    h.agent.target_init = TargetInit::Copy;
    h.agent.loss_reduction = LossReduction::TakenAction;
    h.agent.replay_sampling = ReplaySampling::Uniform;
    h
}

/// The configuration of the `kerb` run in docs/RESULTS.md that passes 900. What differs from
/// the seed code, each tried against the alternatives there: the action held 2 frames while
/// training and 1 (every frame) when evaluating; 4-step Double-DQN targets with γ 0.9933
/// (0.99 per 3 frames) on uniform replay of 75,000 decisions; the taken action's loss only; a
/// copied target synced every 1,500 updates; batch 32; Adam 2.5e-4 decayed linearly to 2.5e-5
/// over 600,000 updates (ε 1e-8) with gradient-norm clip 10; ε linear to 0.02 over 75,000
/// decisions; standard episodes cut by `kerb-train` rules, the env's termination honoured; every
/// 50 episodes a greedy evaluation on 100 validation tracks (seeds 2,000,000+, disjoint from the
/// test tracks from 1,000,000) keeps the best checkpoint. The seed code's input (full 96×96 frame,
/// its gray, one frame) stays: cropped gray, 2- and 3-frame stacks and batch 64 did no better.
fn kerb() -> Hyperparameters {
    let mut h = seed();
    h.agent = AgentConfig {
        preprocess: PreprocessMode::Seed,
        gray_crop: false,
        frame_stack: 1,
        learning_rate: 2.5e-4,
        learning_rate_final: Some(2.5e-5),
        learning_rate_decay_steps: 600_000,
        adam_epsilon: 1e-8,
        gamma: 0.9933,
        batch_size: 32,
        buffer_size: 75_000,
        learning_starts: 1_000,
        train_frequency: 1,
        n_step: 4,
        target_update_interval: 1_500,
        target_update_unit: TargetUpdateUnit::Steps,
        target_init: TargetInit::Copy,
        loss_reduction: LossReduction::TakenAction,
        replay_sampling: ReplaySampling::Uniform,
        max_grad_norm: Some(10.0),
        exploration_schedule: ExplorationSchedule::Linear,
        exploration_initial_eps: 1.0,
        exploration_final_eps: 0.02,
        exploration_decay: 0.9999,
        exploration_steps: 75_000,
    };
    h.run = RunConfig {
        episodes: 1500,
        train_rules: EpisodeRules::KerbTrain,
        action_repeat: 2,
        eval_action_repeat: Some(1),
        ignore_env_termination: false,
        max_episode_steps: Some(kerb_env::constants::MAX_EPISODE_STEPS),
        lap_rule: LapRule::Reference,
        checkpoint_interval: 50,
        eval_interval: 50,
        eval_episodes: 100,
        eval_rules: EpisodeRules::Standard,
        eval_seed: VALIDATION_TRACK_SEED,
    };
    h
}

impl RunConfig {
    /// Env frames per decision when evaluating: `eval_action_repeat`, else `action_repeat`.
    pub fn evaluation_action_repeat(&self) -> usize {
        self.eval_action_repeat.unwrap_or(self.action_repeat)
    }
}

impl Hyperparameters {
    /// This set as a flat JSON object.
    pub fn to_map(&self) -> Map<String, Value> {
        match serde_json::to_value(self) {
            Ok(Value::Object(map)) => map,
            _ => unreachable!("Hyperparameters always serialise to an object"),
        }
    }

    /// Applies `overrides` key by key: unknown keys and ill-typed values are refused with the
    /// key named, then every value is range-checked.
    pub fn with_overrides(&self, overrides: &Map<String, Value>) -> Result<Self, ConfigError> {
        let base = self.to_map();
        let mut merged = base.clone();
        for (key, value) in overrides {
            if !base.contains_key(key) {
                return Err(ConfigError::UnknownField { field: key.clone() });
            }
            let mut single = base.clone();
            single.insert(key.clone(), value.clone());
            if let Err(e) = serde_json::from_value::<Hyperparameters>(Value::Object(single)) {
                return Err(invalid(key, clean_serde_message(&e.to_string())));
            }
            merged.insert(key.clone(), value.clone());
        }
        let resolved: Hyperparameters = serde_json::from_value(Value::Object(merged))
            .map_err(|e| invalid("hyperparameters", e.to_string()))?;
        resolved.validate()?;
        Ok(resolved)
    }

    /// Range checks, each naming its field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let a = &self.agent;
        let r = &self.run;
        check(a.frame_stack, "frame_stack", 1..=8)?;
        check_f(a.learning_rate, "learning_rate", 1e-8, 1.0)?;
        check_f(a.adam_epsilon, "adam_epsilon", 1e-12, 1.0)?;
        check_f(a.gamma, "gamma", 0.0, 1.0)?;
        check(a.batch_size, "batch_size", 1..=4096)?;
        check(a.buffer_size, "buffer_size", 1..=2_000_000)?;
        if a.batch_size > a.buffer_size {
            return Err(invalid("batch_size", "must not exceed buffer_size"));
        }
        check(a.learning_starts, "learning_starts", 0..=2_000_000)?;
        check(a.train_frequency, "train_frequency", 1..=10_000)?;
        check(a.n_step, "n_step", 1..=20)?;
        check(
            a.target_update_interval,
            "target_update_interval",
            1..=10_000_000,
        )?;
        if let Some(rate) = a.learning_rate_final {
            check_f(rate, "learning_rate_final", 1e-10, 1.0)?;
            check(
                a.learning_rate_decay_steps,
                "learning_rate_decay_steps",
                1..=1_000_000_000,
            )?;
        }
        if let Some(norm) = a.max_grad_norm {
            check_f(norm, "max_grad_norm", 1e-6, 1e6)?;
        }
        check_f(
            a.exploration_initial_eps,
            "exploration_initial_eps",
            0.0,
            1.0,
        )?;
        check_f(a.exploration_final_eps, "exploration_final_eps", 0.0, 1.0)?;
        if a.exploration_final_eps > a.exploration_initial_eps {
            return Err(invalid(
                "exploration_final_eps",
                "must not exceed exploration_initial_eps",
            ));
        }
        check_f(a.exploration_decay, "exploration_decay", 0.0, 1.0)?;
        check(a.exploration_steps, "exploration_steps", 1..=1_000_000_000)?;
        check(r.episodes, "episodes", 1..=1_000_000)?;
        check(r.action_repeat, "action_repeat", 1..=MAX_ACTION_REPEAT)?;
        if let Some(repeat) = r.eval_action_repeat {
            check(repeat, "eval_action_repeat", 1..=MAX_ACTION_REPEAT)?;
        }
        if let Some(steps) = r.max_episode_steps {
            check(steps, "max_episode_steps", 1..=1_000_000)?;
        }
        check(r.checkpoint_interval, "checkpoint_interval", 1..=1_000_000)?;
        check(r.eval_interval, "eval_interval", 0..=1_000_000)?;
        check(r.eval_episodes, "eval_episodes", 1..=10_000)?;
        if !r.eval_rules.evaluates() {
            return Err(invalid(
                "eval_rules",
                "evaluation uses seed-test or standard",
            ));
        }
        Ok(())
    }
}

fn check<T: PartialOrd + std::fmt::Display + Copy>(
    value: T,
    field: &str,
    range: std::ops::RangeInclusive<T>,
) -> Result<(), ConfigError> {
    if range.contains(&value) {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("{value} is outside {}..={}", range.start(), range.end()),
        ))
    }
}

fn check_f(value: f64, field: &str, low: f64, high: f64) -> Result<(), ConfigError> {
    if value.is_finite() && (low..=high).contains(&value) {
        Ok(())
    } else {
        Err(invalid(field, format!("{value} is outside {low}..={high}")))
    }
}

/// serde names the struct and position; the field is reported separately, so keep the reason.
fn clean_serde_message(message: &str) -> String {
    message
        .split(" at line ")
        .next()
        .unwrap_or(message)
        .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn map(v: Value) -> Map<String, Value> {
        v.as_object().unwrap().clone()
    }

    #[test]
    fn every_preset_is_valid_and_round_trips() {
        for p in [Preset::Seed, Preset::Paper, Preset::Kerb] {
            let h = p.hyperparameters();
            h.validate().unwrap();
            let back: Hyperparameters = serde_json::from_value(Value::Object(h.to_map())).unwrap();
            assert_eq!(back, h);
        }
    }

    #[test]
    fn overrides_apply_by_key() {
        let h = Preset::Seed
            .resolve(&map(json!({"learning_rate": 1e-3, "preprocess": "gray"})))
            .unwrap();
        assert_eq!(h.agent.learning_rate, 1e-3);
        assert_eq!(h.agent.preprocess, PreprocessMode::Gray);
        assert_eq!(h.agent.batch_size, 10);
    }

    #[test]
    fn unknown_keys_and_bad_values_name_the_field() {
        let e = Preset::Seed.resolve(&map(json!({"lr": 1}))).unwrap_err();
        assert_eq!(e, ConfigError::UnknownField { field: "lr".into() });
        let e = Preset::Seed
            .resolve(&map(json!({"gamma": 1.5})))
            .unwrap_err();
        assert_eq!(e.field(), "gamma");
        let e = Preset::Seed
            .resolve(&map(json!({"batch_size": "x"})))
            .unwrap_err();
        assert_eq!(e.field(), "batch_size");
        let e = Preset::Seed
            .resolve(&map(json!({"batch_size": 20000})))
            .unwrap_err();
        assert_eq!(e.field(), "batch_size");
        for rules in ["seed-train", "kerb-train", "sideways"] {
            let e = Preset::Kerb
                .resolve(&map(json!({ "eval_rules": rules })))
                .unwrap_err();
            assert_eq!(e.field(), "eval_rules", "{rules}");
        }
    }

    #[test]
    fn a_decaying_rate_needs_a_valid_end_and_a_length() {
        let h = Preset::Kerb
            .resolve(&map(
                json!({"learning_rate_final": 2.5e-5, "learning_rate_decay_steps": 400000}),
            ))
            .unwrap();
        assert_eq!(h.agent.learning_rate_final, Some(2.5e-5));
        let e = Preset::Kerb
            .resolve(&map(
                json!({"learning_rate_final": -1.0, "learning_rate_decay_steps": 10}),
            ))
            .unwrap_err();
        assert_eq!(e.field(), "learning_rate_final");
        let e = Preset::Seed
            .resolve(&map(json!({"learning_rate_final": 1e-5})))
            .unwrap_err();
        assert_eq!(e.field(), "learning_rate_decay_steps");
        // Checkpoints written before the schedule existed lack both keys: a constant rate.
        let mut old = Preset::Kerb.hyperparameters().to_map();
        old.remove("learning_rate_final");
        old.remove("learning_rate_decay_steps");
        let h: Hyperparameters = serde_json::from_value(Value::Object(old)).unwrap();
        assert_eq!(h.agent.learning_rate_final, None);
    }

    #[test]
    fn evaluation_decides_at_its_own_repeat_or_the_training_one() {
        let h = Preset::Seed.hyperparameters();
        assert_eq!(h.run.evaluation_action_repeat(), 3);
        let h = Preset::Seed
            .resolve(&map(json!({"eval_action_repeat": 2})))
            .unwrap();
        assert_eq!(h.run.evaluation_action_repeat(), 2);
        for bad in [0, 17] {
            let e = Preset::Seed
                .resolve(&map(json!({"eval_action_repeat": bad})))
                .unwrap_err();
            assert_eq!(e.field(), "eval_action_repeat");
        }
    }
}
