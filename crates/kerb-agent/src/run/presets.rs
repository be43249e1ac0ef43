//! The hyperparameter set and its presets: `seed` (the seed code exactly), `paper` (what the
//! paper describes) and `kerb` (our best configuration). Overrides are applied by key, checked
//! against the known keys, and every value is range-checked with its field named.

use super::eval::{DEFAULT_EVAL_EPISODES, TEST_TRACK_SEED, VALIDATION_TRACK_SEED};
use super::policy::PolicyRule;
use super::rules::EpisodeRules;
use crate::config::{
    AgentConfig, ExplorationSchedule, LossReduction, PreprocessMode, ReplaySampling, TargetInit,
    TargetUpdateUnit,
};
use kerb_env::LapRule;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use serde_with::{DeserializeFromStr, SerializeDisplay};
use std::sync::OnceLock;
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
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RunConfig {
    /// Training episodes.
    #[schemars(range(min = 1, max = 1_000_000))]
    pub episodes: u64,
    /// Rules of training episodes.
    pub train_rules: EpisodeRules,
    /// Env frames per decision (the action is repeated; rewards are summed).
    #[schemars(range(min = 1, max = MAX_ACTION_REPEAT))]
    pub action_repeat: usize,
    /// Env frames per decision in `standard` evaluation episodes (`None`: `action_repeat`).
    /// The learnt values carry over to a shorter hold: the `kerb` preset trains at 2 frames
    /// and scores higher deciding every frame (docs/NOTEBOOK.md).
    #[serde(default)]
    #[schemars(range(min = 1, max = MAX_ACTION_REPEAT))]
    pub eval_action_repeat: Option<usize>,
    /// Ignore the env's own termination in training, as the seed code's `done` bug did.
    pub ignore_env_termination: bool,
    /// Env step limit (`None`: none, as the seed code's unwrapped env).
    #[schemars(range(min = 1, max = 1_000_000))]
    pub max_episode_steps: Option<u32>,
    /// Lap completion rule of the env.
    pub lap_rule: LapRule,
    /// Keep a periodic checkpoint every this many episodes (the latest is kept after each).
    #[schemars(range(min = 1, max = 1_000_000))]
    pub checkpoint_interval: u64,
    /// Evaluate every this many training episodes (0: never).
    #[schemars(range(min = 0, max = 1_000_000))]
    pub eval_interval: u64,
    /// Episodes per evaluation.
    #[schemars(range(min = 1, max = 10_000))]
    pub eval_episodes: u64,
    /// Rules of evaluation episodes.
    #[schemars(schema_with = "evaluation_rules_schema")]
    pub eval_rules: EpisodeRules,
    /// Track seed of the first evaluation episode; episode i uses `eval_seed + i`.
    #[schemars(range(min = 0, max = u64::MAX))]
    pub eval_seed: u64,
    /// Stop training once this many evaluations in a row have not beaten the best one (whose
    /// checkpoint is kept as `best`); none: train every episode of the budget.
    #[serde(default)]
    #[schemars(range(min = 1, max = 1_000_000))]
    pub early_stop_patience: Option<u64>,
    /// Episodes before which no early stop is made, however long the best has stood: early
    /// in training the validation mean can sit still while the agent is still exploring.
    #[serde(default)]
    #[schemars(range(min = 0, max = 1_000_000))]
    pub early_stop_after: u64,
    /// Reward taken off a training decision for each tile the car passed without touching it
    /// (0: none; evaluations never shape). Such a lap never finishes, so under `standard` rules
    /// a skipped tile costs the frames up to the step limit (tens of points), while the training
    /// reward alone sees one tile's reward, and no discounted value can link the two.
    #[serde(default)]
    #[schemars(range(min = 0.0, max = 1000.0))]
    pub skipped_tile_penalty: f64,
    /// The checkpoints a finished run plays, chosen from its validations: `final` (the last),
    /// `best` (the highest validation mean), `top-K` (the K highest, greedy on the mean of
    /// their Q-values) or `distil-K` (one network taught by those K after training); a
    /// `top-K` or `distil-K` run keeps a periodic checkpoint at every validation.
    #[serde(default)]
    pub policy: PolicyRule,
    /// Adam steps a `distil-K` policy's student takes after training (no other rule reads
    /// it).
    #[serde(default = "default_distil_updates")]
    #[schemars(range(min = 1, max = 10_000_000))]
    pub distil_updates: u64,
    /// Train on Gymnasium's domain-randomised colours: every training episode's road,
    /// background and grass colours drawn at its reset, before its track (so its tracks are
    /// other than a plain run's). Validations play the default colours, as the test tracks
    /// do; an evaluation plays random ones when it asks (`kerb eval --domain-randomize`, an
    /// eval job's `domain_randomize`).
    #[serde(default)]
    pub domain_randomize: bool,
}

/// The student's Adam steps of a `distil-K` policy that names no count.
pub const DEFAULT_DISTIL_UPDATES: u64 = 30_000;

fn default_distil_updates() -> u64 {
    DEFAULT_DISTIL_UPDATES
}

impl RunConfig {
    /// These settings with the policy's own (the rule and its distillation) at their
    /// defaults: two runs that agree on this train alike, whatever they play.
    pub fn training_only(&self) -> RunConfig {
        RunConfig {
            policy: PolicyRule::Final,
            distil_updates: DEFAULT_DISTIL_UPDATES,
            ..self.clone()
        }
    }
}

/// The complete, resolved hyperparameter set of a run (flat: every key at the top level).
/// Each key's range is written once, as its `#[schemars(range)]`: [`hyperparameter_schema`]
/// describes it to API clients and [`Hyperparameters::validate`] enforces it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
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
            learning_rate_decay_start: 0,
            adam_epsilon: 1e-7,
            gamma: 0.99,
            batch_size: 10,
            buffer_size: 10_000,
            learning_starts: 10,
            update_shards: 1,
            train_frequency: 1,
            augment_shift: 0,
            n_step: 1,
            target_update_interval: 5,
            target_update_unit: TargetUpdateUnit::Episodes,
            target_update_tau: 1.0,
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
            early_stop_patience: None,
            early_stop_after: 0,
            skipped_tile_penalty: 0.0,
            policy: PolicyRule::Final,
            distil_updates: DEFAULT_DISTIL_UPDATES,
            domain_randomize: false,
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

/// kerb's configuration (docs/NOTEBOOK.md). What differs from the seed code, each tried against the
/// alternatives there: the action held 2 frames while training and 1 (every frame) when evaluating;
/// 4-step Double-DQN targets with γ 0.9933 (0.99 per 3 frames) on uniform replay of 75,000
/// decisions; the taken action's loss only; a copied target synced every 1,500 updates; batch 32,
/// its gradient computed as two shards of 16 (one per core; the same bits on one); Adam 2.5e-4
/// decayed linearly to 2.5e-5 over 600,000 updates (ε 1e-8) with gradient-norm clip 10; ε linear to
/// 0.02 over 75,000 decisions; standard episodes cut by `kerb-train-terminal` rules (the
/// 50-decision negative streak ends an episode as a termination, so the standing car's last target
/// does not bootstrap: seeds 0–4 912.2, every seed over 900, against 908.4 with the cut a
/// truncation), the env's termination honoured, and 10 points off the training reward for each tile
/// the car passes without touching (a lap with one never finishes: seeds 0–2 scored 916.6 with it,
/// 883.1 without, docs/NOTEBOOK.md); every 50 episodes a greedy evaluation on 200 validation tracks
/// (seeds 2,000,000+, disjoint from the test tracks from 1,000,000; of seeds 0–4, four keep the
/// checkpoint 100 tracks kept, and on seed 2 the one 100 kept was worse on 100 tracks neither
/// selection used) keeps the best checkpoint, and from episode 800 a run stops once 4 evaluations
/// in a row have not beaten it, at most 1,500 episodes (the budget decides only runs still
/// improving: of seeds 0–6, two found a better validation checkpoint between 1,200 and 1,500, seeds
/// 4 and 5, 918.9 → 923.3 and 907.3 → 914.6 on the test tracks, and none a worse one); seeds 0–4
/// score 914.1 on the test tracks (913.1 with 100 validation tracks). The seed code's input (full
/// 96×96 frame, its gray, one frame) stays: cropped gray, 2- and 3-frame stacks and batch 64 did no
/// better.
fn kerb() -> Hyperparameters {
    let mut h = seed();
    h.agent = AgentConfig {
        preprocess: PreprocessMode::Seed,
        gray_crop: false,
        frame_stack: 1,
        learning_rate: 2.5e-4,
        learning_rate_final: Some(2.5e-5),
        learning_rate_decay_steps: 600_000,
        learning_rate_decay_start: 0,
        adam_epsilon: 1e-8,
        gamma: 0.9933,
        batch_size: 32,
        buffer_size: 75_000,
        learning_starts: 1_000,
        update_shards: 2,
        train_frequency: 1,
        augment_shift: 0,
        n_step: 4,
        target_update_interval: 1_500,
        target_update_unit: TargetUpdateUnit::Steps,
        target_update_tau: 1.0,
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
        train_rules: EpisodeRules::KerbTrainTerminal,
        action_repeat: 2,
        eval_action_repeat: Some(1),
        ignore_env_termination: false,
        max_episode_steps: Some(kerb_env::MAX_EPISODE_STEPS),
        lap_rule: LapRule::Reference,
        checkpoint_interval: 50,
        eval_interval: 50,
        eval_episodes: 200,
        eval_rules: EpisodeRules::Standard,
        eval_seed: VALIDATION_TRACK_SEED,
        early_stop_patience: Some(4),
        early_stop_after: 800,
        skipped_tile_penalty: 10.0,
        policy: PolicyRule::TopK(3),
        distil_updates: DEFAULT_DISTIL_UPDATES,
        domain_randomize: false,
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

    /// Range checks, each naming its field: every key against its schema (see
    /// [`hyperparameter_schema`]). The ranges are chosen so that every combination in range
    /// is a run (the largest batch fits the smallest buffer); a set built in code is checked
    /// for that too.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (key, value) in self.to_map() {
            check_against_schema(&key, &value)?;
        }
        if self.agent.batch_size > self.agent.buffer_size {
            return Err(invalid("batch_size", "must not exceed buffer_size"));
        }
        Ok(())
    }
}

/// The JSON Schema of a hyperparameter override object (what a train job's `hyperparameters`
/// and `kerb train --set` accept): every key with its type, range or names and its doc
/// comment, no other key, none required. Any object it accepts is a valid override. `api/openapi.yaml` embeds it, and a test keeps the
/// two equal.
pub fn hyperparameter_schema() -> &'static Value {
    static SCHEMA: OnceLock<Value> = OnceLock::new();
    SCHEMA.get_or_init(|| {
        let generator = schemars::generate::SchemaSettings::draft2020_12()
            .with(|s| s.inline_subschemas = true)
            .into_generator();
        let mut schema = generator
            .into_root_schema_for::<Hyperparameters>()
            .to_value();
        if let Some(object) = schema.as_object_mut() {
            for key in ["$schema", "title", "description", "required"] {
                object.remove(key);
            }
            object.insert("additionalProperties".into(), Value::Bool(false));
        }
        drop_formats(&mut schema);
        schema
    })
}

/// Removes schemars' `format` annotations (`uint`, `double`, …): no JSON Schema format, so
/// clients ignore them, and the ranges already say what they mean.
fn drop_formats(schema: &mut Value) {
    match schema {
        Value::Object(object) => {
            object.remove("format");
            object.values_mut().for_each(drop_formats);
        }
        Value::Array(items) => items.iter_mut().for_each(drop_formats),
        _ => {}
    }
}

/// `evaluation` rules only: the schema of `eval_rules`.
fn evaluation_rules_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
    let names: Vec<&str> = EpisodeRules::EVALUATION.iter().map(|r| r.name()).collect();
    schemars::json_schema!({ "type": "string", "enum": names })
}

/// One value against its key's `minimum`, `maximum` and `enum` (serde has checked its type).
fn check_against_schema(key: &str, value: &Value) -> Result<(), ConfigError> {
    let Some(schema) = hyperparameter_schema()["properties"].get(key) else {
        return Err(ConfigError::UnknownField {
            field: key.to_string(),
        });
    };
    if value.is_null() {
        return Ok(());
    }
    if let Some(names) = schema.get("enum").and_then(Value::as_array)
        && !names.contains(value)
    {
        let names: Vec<String> = names.iter().map(Value::to_string).collect();
        return Err(invalid(
            key,
            format!("{value} is not one of {}", names.join(", ")),
        ));
    }
    let (low, high) = (schema.get("minimum"), schema.get("maximum"));
    let number = value.as_f64();
    let below = low
        .and_then(Value::as_f64)
        .zip(number)
        .is_some_and(|(l, v)| v < l);
    let above = high
        .and_then(Value::as_f64)
        .zip(number)
        .is_some_and(|(h, v)| v > h);
    if below || above {
        let bound = |b: Option<&Value>| b.map_or(String::new(), Value::to_string);
        return Err(invalid(
            key,
            format!("{value} is outside {}..={}", bound(low), bound(high)),
        ));
    }
    Ok(())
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
        for rules in [
            "seed-train",
            "kerb-train",
            "kerb-train-terminal",
            "sideways",
        ] {
            let e = Preset::Kerb
                .resolve(&map(json!({ "eval_rules": rules })))
                .unwrap_err();
            assert_eq!(e.field(), "eval_rules", "{rules}");
        }
    }

    #[test]
    fn the_skipped_tile_penalty_is_any_preset_s_and_never_negative() {
        // No rule between keys (api/openapi.yaml promises every in-range combination runs).
        for preset in [Preset::Seed, Preset::Kerb] {
            let h = preset
                .resolve(&map(json!({"skipped_tile_penalty": 10.0})))
                .unwrap();
            assert_eq!(h.run.skipped_tile_penalty, 10.0);
        }
        let e = Preset::Kerb
            .resolve(&map(json!({"skipped_tile_penalty": -1.0})))
            .unwrap_err();
        assert_eq!(e.field(), "skipped_tile_penalty");
    }

    #[test]
    fn a_decaying_rate_needs_a_valid_end() {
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
        // No decay length (the seed preset's 0): the final rate from the first step.
        let h = Preset::Seed
            .resolve(&map(json!({"learning_rate_final": 1e-5})))
            .unwrap();
        assert_eq!(crate::ddqn::scheduled_learning_rate(&h.agent, 0), 1e-5);
        // Checkpoints written before the schedule existed lack both keys: a constant rate.
        let mut old = Preset::Kerb.hyperparameters().to_map();
        old.remove("learning_rate_final");
        old.remove("learning_rate_decay_steps");
        old.remove("learning_rate_decay_start");
        let h: Hyperparameters = serde_json::from_value(Value::Object(old)).unwrap();
        assert_eq!(h.agent.learning_rate_final, None);
        assert_eq!(h.agent.learning_rate_decay_start, 0);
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
