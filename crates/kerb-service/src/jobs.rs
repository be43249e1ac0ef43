//! The job domain: kinds, states, and parsing a submission into a checked job once, so the
//! store and scheduler never see unchecked input.

use kerb_agent::run::eval::{DEFAULT_EVAL_EPISODES, TEST_TRACK_SEED, TrackSet};
use kerb_agent::run::presets::MAX_ACTION_REPEAT;
use kerb_agent::run::{ConfigError, EpisodeRules, Hyperparameters, Policy, Preset};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use serde_with::{DeserializeFromStr, SerializeDisplay};
use strum::{Display, EnumString, IntoStaticStr, VariantArray};
use thiserror::Error;

/// What a job does.
#[derive(Clone, Copy, Debug, PartialEq, Eq, EnumString, IntoStaticStr, Display)]
#[strum(serialize_all = "lowercase")]
#[derive(SerializeDisplay, DeserializeFromStr)]
pub enum JobKind {
    /// Train an agent.
    Train,
    /// Evaluate a checkpoint.
    Eval,
}

/// Where a job is in its life. The only place job states are defined.
#[derive(Clone, Copy, Debug, PartialEq, Eq, EnumString, IntoStaticStr, Display, VariantArray)]
#[strum(serialize_all = "lowercase")]
#[derive(SerializeDisplay, DeserializeFromStr)]
pub enum JobStatus {
    /// Waiting for a worker.
    Queued,
    /// Held by a worker's lease.
    Running,
    /// Finished its episode budget.
    Succeeded,
    /// Stopped by an error.
    Failed,
    /// Stopped on request.
    Cancelled,
}

impl JobStatus {
    /// Whether the job will not run again by itself.
    pub fn is_finished(self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Cancelled
        )
    }
}

/// Which checkpoint of a training job an evaluation uses.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum CheckpointWhich {
    /// A named slot: `latest` or `best`.
    Slot(CheckpointSlot),
    /// The checkpoint written after this many episodes.
    Episode(u64),
}

/// Named checkpoint slots a reference may use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CheckpointSlot {
    /// The most recent checkpoint.
    Latest,
    /// The best-evaluating checkpoint.
    Best,
    /// The network a `distil-K` policy taught after training.
    Distilled,
}

/// A reference to a training job's checkpoint.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointRef {
    /// The training job.
    pub job_id: String,
    /// Which of its checkpoints.
    pub which: CheckpointWhich,
}

/// An evaluation job's settings, as stored.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalJobSettings {
    /// Episodes to run.
    pub episodes: u64,
    /// Track seed of episode 0.
    pub seed: u64,
    /// Episode rules.
    pub rules: EpisodeRules,
    /// Env step limit for `standard` rules.
    pub max_episode_steps: Option<u32>,
    /// Env frames per decision (`None`: the checkpoint's own).
    #[serde(default)]
    pub action_repeat: Option<usize>,
    /// Play Gymnasium's domain-randomised colours.
    #[serde(default)]
    pub domain_randomize: bool,
    /// Keep the first episode as a GIF.
    pub record: bool,
    /// The checkpoint asked for.
    pub checkpoint: CheckpointRef,
    /// Further checkpoints played with `checkpoint` as an ensemble: greedy on the mean of
    /// their Q-values (empty: `checkpoint` alone). Settings stored before ensembles existed
    /// read as empty.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ensemble: Vec<CheckpointRef>,
    /// The training job whose policy `checkpoint` and `ensemble` are (its members, filled in
    /// at submission by [`EvalJobSettings::play_policy`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<PolicyRef>,
    /// The named track set `seed` is the first of, when the submission named one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracks: Option<TrackSet>,
}

/// A reference to a finished training job's policy.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyRef {
    /// The training job.
    pub job_id: String,
}

/// References to the checkpoints `policy` plays, a policy of training job `job_id`: first
/// member first.
pub fn policy_references(job_id: &str, policy: &Policy) -> Vec<CheckpointRef> {
    policy
        .members
        .iter()
        .map(|m| CheckpointRef {
            job_id: job_id.to_string(),
            which: match m.checkpoint.as_str() {
                "latest" => CheckpointWhich::Slot(CheckpointSlot::Latest),
                "best" => CheckpointWhich::Slot(CheckpointSlot::Best),
                // A job distils once, by its own rule: its one `distilled` checkpoint.
                slot if slot.starts_with("distil-") => {
                    CheckpointWhich::Slot(CheckpointSlot::Distilled)
                }
                _ => CheckpointWhich::Episode(m.episode),
            },
        })
        .collect()
}

impl EvalJobSettings {
    /// Plays `policy`, the policy of training job `job_id`: its first member as `checkpoint`,
    /// the others as `ensemble`.
    pub fn play_policy(&mut self, job_id: &str, policy: &Policy) {
        let mut members = policy_references(job_id, policy).into_iter();
        if let Some(first) = members.next() {
            self.checkpoint = first;
        }
        self.ensemble = members.collect();
    }
}

/// What a job runs with, once checked.
#[derive(Clone, Debug, PartialEq)]
pub enum JobSettings {
    /// Training with these hyperparameters.
    Train(Box<Hyperparameters>),
    /// Evaluation with these settings.
    Eval(EvalJobSettings),
}

impl JobSettings {
    /// The stored JSON form.
    pub fn to_json(&self) -> Value {
        match self {
            JobSettings::Train(h) => Value::Object(h.to_map()),
            JobSettings::Eval(e) => serde_json::to_value(e).unwrap_or(Value::Null),
        }
    }

    /// Reads the stored JSON form back.
    pub fn from_json(kind: JobKind, value: Value) -> Result<Self, serde_json::Error> {
        Ok(match kind {
            JobKind::Train => JobSettings::Train(Box::new(serde_json::from_value(value)?)),
            JobKind::Eval => JobSettings::Eval(serde_json::from_value(value)?),
        })
    }
}

/// A checked submission, ready to store.
#[derive(Clone, Debug, PartialEq)]
pub struct NewJob {
    /// Kind.
    pub kind: JobKind,
    /// Higher runs first; equal priorities run in submission order.
    pub priority: i64,
    /// Run seed (train) or first track seed (eval).
    pub seed: u64,
    /// Episodes the job will run.
    pub total_episodes: u64,
    /// Client key for idempotent submission.
    pub submission_id: Option<String>,
    /// The body as submitted, compared on a repeated `submission_id`.
    pub request: Value,
    /// Resolved settings.
    pub settings: JobSettings,
    /// The experiment the job belongs to, when one made it.
    pub experiment_id: Option<String>,
}

/// Why a submission was refused, with the field named.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SubmissionError {
    /// The body is not a JSON object.
    #[error("the request body must be a JSON object")]
    NotAnObject,
    /// A key that a submission does not have.
    #[error("unknown field `{0}`")]
    UnknownField(String),
    /// A field with a wrong type, value, or one that does not apply to this kind.
    #[error("invalid value for `{field}`: {message}")]
    Invalid {
        /// The field.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// A hyperparameter override was refused.
    #[error(transparent)]
    Hyperparameter(#[from] ConfigError),
}

impl SubmissionError {
    /// The field the error is about, if any.
    pub fn field(&self) -> Option<&str> {
        match self {
            SubmissionError::NotAnObject => None,
            SubmissionError::UnknownField(field) | SubmissionError::Invalid { field, .. } => {
                Some(field)
            }
            SubmissionError::Hyperparameter(e) => Some(e.field()),
        }
    }
}

const SUBMISSION_FIELDS: [&str; 13] = [
    "kind",
    "preset",
    "seed",
    "episodes",
    "hyperparameters",
    "checkpoint",
    "ensemble",
    "policy",
    "tracks",
    "submission_id",
    "priority",
    "record",
    "rules",
];
const TRAIN_ONLY: [&str; 1] = ["preset"];
const EVAL_ONLY: [&str; 6] = [
    "checkpoint",
    "ensemble",
    "policy",
    "tracks",
    "record",
    "rules",
];
/// The most further checkpoints an ensemble takes: each is a network evaluated every
/// decision, so the cap bounds an eval job's cost per step.
pub const MAX_ENSEMBLE_MEMBERS: usize = 15;
/// The hyperparameters an evaluation accepts.
const EVAL_HYPERPARAMETERS: [&str; 3] = ["max_episode_steps", "action_repeat", "domain_randomize"];
const MAX_EVAL_EPISODES: u64 = 100_000;
const PRIORITY_RANGE: std::ops::RangeInclusive<i64> = -1000..=1000;

fn invalid(field: &str, message: impl Into<String>) -> SubmissionError {
    SubmissionError::Invalid {
        field: field.to_string(),
        message: message.into(),
    }
}

/// Reads an optional field as `T`, naming the field when it does not fit.
/// A top-level field: absent is `None`; `null` is refused, as the schema allows no null and
/// leaving the field out already asks for its default.
fn field<T: serde::de::DeserializeOwned>(
    body: &Map<String, Value>,
    name: &str,
) -> Result<Option<T>, SubmissionError> {
    match body.get(name) {
        None => Ok(None),
        Some(Value::Null) => Err(invalid(
            name,
            "must not be null; leave it out for the default",
        )),
        Some(v) => serde_json::from_value(v.clone())
            .map(Some)
            .map_err(|e| invalid(name, e.to_string())),
    }
}

/// `value` with every number that has no fractional part written as an integer: JSON Schema
/// counts `3.0` as an integer, and serde's integer fields refuse it. Float fields take
/// integers, so nothing else changes.
fn integral_numbers(value: &Value) -> Value {
    match value {
        Value::Number(n) => n
            .as_f64()
            .filter(|f| n.is_f64() && f.fract() == 0.0)
            .and_then(|f| {
                // `u64::MAX as f64` is 2^64, one past the largest u64.
                if (0.0..u64::MAX as f64).contains(&f) {
                    Some(Value::from(f as u64))
                } else if (i64::MIN as f64..0.0).contains(&f) {
                    Some(Value::from(f as i64))
                } else {
                    None
                }
            })
            .unwrap_or_else(|| value.clone()),
        Value::Array(items) => Value::Array(items.iter().map(integral_numbers).collect()),
        Value::Object(map) => Value::Object(
            map.iter()
                .map(|(k, v)| (k.clone(), integral_numbers(v)))
                .collect(),
        ),
        Value::Null | Value::Bool(_) | Value::String(_) => value.clone(),
    }
}

impl NewJob {
    /// Checks a submission body and resolves its settings.
    pub fn parse(body: &Value) -> Result<NewJob, SubmissionError> {
        let normalized = integral_numbers(body);
        let map = normalized.as_object().ok_or(SubmissionError::NotAnObject)?;
        if let Some(unknown) = map
            .keys()
            .find(|k| !SUBMISSION_FIELDS.contains(&k.as_str()))
        {
            return Err(SubmissionError::UnknownField(unknown.clone()));
        }
        let kind: JobKind =
            field(map, "kind")?.ok_or_else(|| invalid("kind", "required: train or eval"))?;
        let not_for = match kind {
            JobKind::Train => &EVAL_ONLY[..],
            JobKind::Eval => &TRAIN_ONLY[..],
        };
        if let Some(k) = not_for.iter().find(|k| map.contains_key(**k)) {
            return Err(invalid(k, format!("not allowed for {kind} jobs")));
        }
        let priority: i64 = field(map, "priority")?.unwrap_or(0);
        if !PRIORITY_RANGE.contains(&priority) {
            return Err(invalid("priority", "must be within -1000..=1000"));
        }
        let submission_id: Option<String> = field(map, "submission_id")?;
        if let Some(id) = &submission_id
            && !(1..=128).contains(&id.chars().count())
        {
            return Err(invalid("submission_id", "must be 1 to 128 characters"));
        }
        let overrides: Map<String, Value> = field(map, "hyperparameters")?.unwrap_or_default();
        let (seed, total_episodes, settings) = match kind {
            JobKind::Train => parse_train(map, overrides)?,
            JobKind::Eval => parse_eval(map, overrides)?,
        };
        Ok(NewJob {
            kind,
            priority,
            seed,
            total_episodes,
            submission_id,
            request: body.clone(),
            settings,
            experiment_id: None,
        })
    }
}

fn parse_train(
    map: &Map<String, Value>,
    mut overrides: Map<String, Value>,
) -> Result<(u64, u64, JobSettings), SubmissionError> {
    let preset: Preset = field(map, "preset")?.unwrap_or_default();
    let seed: u64 = field(map, "seed")?.unwrap_or(0);
    // The top-level `episodes` is a shorthand for the hyperparameter of the same name; both
    // at once would leave one of them silently unused.
    if let Some(episodes) = field::<u64>(map, "episodes")? {
        if overrides.contains_key("episodes") {
            return Err(invalid(
                "episodes",
                "given both at the top level and in hyperparameters; give it once",
            ));
        }
        overrides.insert("episodes".into(), Value::from(episodes));
    }
    let hyperparameters = preset.resolve(&overrides)?;
    let total = hyperparameters.run.episodes;
    Ok((seed, total, JobSettings::Train(Box::new(hyperparameters))))
}

/// An optional integer hyperparameter override within `range`, refused with its key named
/// otherwise.
fn bounded_override<T>(
    overrides: &Map<String, Value>,
    key: &str,
    range: std::ops::RangeInclusive<T>,
) -> Result<Option<T>, ConfigError>
where
    T: serde::de::DeserializeOwned + PartialOrd + std::fmt::Display,
{
    let refused = || ConfigError::InvalidValue {
        field: key.to_string(),
        message: format!(
            "must be an integer within {}..={}",
            range.start(),
            range.end()
        ),
    };
    let value: Option<T> = field(overrides, key).map_err(|_| refused())?;
    match value {
        Some(v) if !range.contains(&v) => Err(refused()),
        _ => Ok(value),
    }
}

fn parse_eval(
    map: &Map<String, Value>,
    overrides: Map<String, Value>,
) -> Result<(u64, u64, JobSettings), SubmissionError> {
    if let Some(k) = overrides
        .keys()
        .find(|k| !EVAL_HYPERPARAMETERS.contains(&k.as_str()))
    {
        return Err(ConfigError::UnknownField { field: k.clone() }.into());
    }
    let max_episode_steps = bounded_override(&overrides, "max_episode_steps", 1..=u32::MAX)?;
    let action_repeat = bounded_override(&overrides, "action_repeat", 1..=MAX_ACTION_REPEAT)?;
    let domain_randomize: bool = field(&overrides, "domain_randomize")
        .map_err(|_| ConfigError::InvalidValue {
            field: "domain_randomize".into(),
            message: "must be true or false".into(),
        })?
        .unwrap_or(false);
    let tracks: Option<TrackSet> = field(map, "tracks")?;
    if tracks.is_some() && map.contains_key("seed") {
        return Err(invalid(
            "tracks",
            "a track set names its first track: send no seed with it",
        ));
    }
    let episodes: u64 = field(map, "episodes")?
        .or(tracks.map(TrackSet::default_episodes))
        .unwrap_or(DEFAULT_EVAL_EPISODES);
    if !(1..=MAX_EVAL_EPISODES).contains(&episodes) {
        return Err(invalid(
            "episodes",
            format!("must be within 1..={MAX_EVAL_EPISODES}"),
        ));
    }
    let rules: EpisodeRules = field(map, "rules")?.unwrap_or(EpisodeRules::Standard);
    if !rules.evaluates() {
        return Err(invalid("rules", "evaluation uses seed-test or standard"));
    }
    let policy: Option<PolicyRef> = field(map, "policy")?;
    let checkpoint: CheckpointRef = match &policy {
        Some(_) if map.contains_key("checkpoint") || map.contains_key("ensemble") => {
            return Err(invalid(
                "policy",
                "a policy names its own checkpoints: send no checkpoint or ensemble with it",
            ));
        }
        // A stand-in until the submission looks the policy up (`play_policy`).
        Some(p) => CheckpointRef {
            job_id: p.job_id.clone(),
            which: CheckpointWhich::Slot(CheckpointSlot::Best),
        },
        None => field(map, "checkpoint")?
            .ok_or_else(|| invalid("checkpoint", "required for eval jobs (or a policy)"))?,
    };
    let ensemble: Vec<CheckpointRef> = field(map, "ensemble")?.unwrap_or_default();
    if ensemble.len() > MAX_ENSEMBLE_MEMBERS {
        return Err(invalid(
            "ensemble",
            format!("at most {MAX_ENSEMBLE_MEMBERS} further checkpoints"),
        ));
    }
    let settings = EvalJobSettings {
        episodes,
        seed: field(map, "seed")?
            .or(tracks.map(TrackSet::first_seed))
            .unwrap_or(TEST_TRACK_SEED),
        rules,
        max_episode_steps,
        action_repeat,
        domain_randomize,
        record: field(map, "record")?.unwrap_or(false),
        checkpoint,
        ensemble,
        policy,
        tracks,
    };
    Ok((settings.seed, episodes, JobSettings::Eval(settings)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn train_defaults_and_episode_shorthand() {
        let job = NewJob::parse(&json!({"kind": "train", "episodes": 3, "seed": 7})).unwrap();
        assert_eq!(
            (job.kind, job.seed, job.total_episodes),
            (JobKind::Train, 7, 3)
        );
        let JobSettings::Train(h) = job.settings else {
            panic!("train settings")
        };
        assert_eq!(h.run.episodes, 3);
        let mut seed = Preset::Seed.hyperparameters();
        seed.run.episodes = 3;
        assert_eq!(*h, seed, "the default preset is the CLI's: seed");
    }

    #[test]
    fn eval_needs_a_checkpoint_and_refuses_train_fields() {
        let e = NewJob::parse(&json!({"kind": "eval"})).unwrap_err();
        assert_eq!(e.field(), Some("checkpoint"));
        let e = NewJob::parse(&json!({"kind": "eval", "preset": "seed"})).unwrap_err();
        assert_eq!(e.field(), Some("preset"));
        let e = NewJob::parse(&json!({"kind": "train", "record": true})).unwrap_err();
        assert_eq!(e.field(), Some("record"));
    }

    #[test]
    fn checkpoint_reference_forms() {
        for (which, expected) in [
            (
                json!("latest"),
                CheckpointWhich::Slot(CheckpointSlot::Latest),
            ),
            (json!("best"), CheckpointWhich::Slot(CheckpointSlot::Best)),
            (json!(4), CheckpointWhich::Episode(4)),
        ] {
            let body = json!({"kind": "eval", "checkpoint": {"job_id": "j", "which": which}});
            let JobSettings::Eval(e) = NewJob::parse(&body).unwrap().settings else {
                panic!("eval settings")
            };
            assert_eq!(e.checkpoint.which, expected);
        }
        let body = json!({"kind": "eval", "checkpoint": {"job_id": "j", "which": "latest"},
            "hyperparameters": {"action_repeat": 2, "max_episode_steps": 500}});
        let JobSettings::Eval(e) = NewJob::parse(&body).unwrap().settings else {
            panic!("eval settings")
        };
        assert_eq!((e.action_repeat, e.max_episode_steps), (Some(2), Some(500)));
        assert!(!e.domain_randomize, "plain colours unless asked");
        let body = json!({"kind": "eval", "checkpoint": {"job_id": "j", "which": "latest"},
            "hyperparameters": {"domain_randomize": true}});
        let JobSettings::Eval(e) = NewJob::parse(&body).unwrap().settings else {
            panic!("eval settings")
        };
        assert!(e.domain_randomize);
        let body = json!({"kind": "eval", "checkpoint": {"job_id": "j", "which": "latest"},
            "hyperparameters": {"domain_randomize": 1}});
        assert_eq!(
            NewJob::parse(&body).unwrap_err().field(),
            Some("domain_randomize")
        );
        let body = json!({"kind": "eval", "checkpoint": {"job_id": "j", "which": "latest"},
            "hyperparameters": {"action_repeat": 17}});
        assert_eq!(
            NewJob::parse(&body).unwrap_err().field(),
            Some("action_repeat")
        );
        let body = json!({"kind": "eval", "checkpoint": {"job_id": "j", "which": "worst"}});
        assert_eq!(
            NewJob::parse(&body).unwrap_err().field(),
            Some("checkpoint")
        );
    }

    #[test]
    fn ensemble_members_parse_and_round_trip() {
        let member = json!({"job_id": "k", "which": 40});
        let body = json!({"kind": "eval", "checkpoint": {"job_id": "j", "which": "best"},
            "ensemble": [member, {"job_id": "j", "which": "latest"}]});
        let job = NewJob::parse(&body).unwrap();
        let JobSettings::Eval(e) = &job.settings else {
            panic!("eval settings")
        };
        assert_eq!(
            e.ensemble,
            [
                CheckpointRef {
                    job_id: "k".into(),
                    which: CheckpointWhich::Episode(40)
                },
                CheckpointRef {
                    job_id: "j".into(),
                    which: CheckpointWhich::Slot(CheckpointSlot::Latest)
                },
            ]
        );
        let stored = job.settings.to_json();
        assert_eq!(
            JobSettings::from_json(JobKind::Eval, stored).unwrap(),
            job.settings
        );

        // Settings stored before ensembles existed have no `ensemble` key, and a lone
        // checkpoint still stores none.
        let lone = json!({"kind": "eval", "checkpoint": {"job_id": "j", "which": "best"}});
        let stored = NewJob::parse(&lone).unwrap().settings.to_json();
        assert!(stored.get("ensemble").is_none(), "{stored}");
        let JobSettings::Eval(e) = JobSettings::from_json(JobKind::Eval, stored).unwrap() else {
            panic!("eval settings")
        };
        assert!(e.ensemble.is_empty());
    }

    #[test]
    fn ensemble_refusals_name_the_field() {
        let member = json!({"job_id": "j", "which": "latest"});
        let too_many = vec![member.clone(); MAX_ENSEMBLE_MEMBERS + 1];
        let at_cap = vec![member.clone(); MAX_ENSEMBLE_MEMBERS];
        let eval =
            |ensemble: Value| json!({"kind": "eval", "checkpoint": member, "ensemble": ensemble});
        assert!(NewJob::parse(&eval(json!(at_cap))).is_ok());
        for ensemble in [
            json!(too_many),
            json!(member),
            json!([{"job_id": "j"}]),
            json!([{"job_id": "j", "which": "worst"}]),
            json!([{"job_id": "j", "which": "best", "extra": 1}]),
            Value::Null,
        ] {
            let e = NewJob::parse(&eval(ensemble.clone())).unwrap_err();
            assert_eq!(e.field(), Some("ensemble"), "{ensemble}");
        }
        let train = json!({"kind": "train", "ensemble": [member]});
        assert_eq!(NewJob::parse(&train).unwrap_err().field(), Some("ensemble"));
    }

    #[test]
    fn errors_name_their_field() {
        let cases = [
            (json!({"kind": "train", "colour": 1}), "colour"),
            (json!({"kind": "walk"}), "kind"),
            (json!({"kind": "train", "priority": 5000}), "priority"),
            (
                json!({"kind": "train", "hyperparameters": {"gamma": 2.0}}),
                "gamma",
            ),
            (json!({"kind": "train", "hyperparameters": {"lr": 1}}), "lr"),
            (
                json!({"kind": "eval", "hyperparameters": {"gamma": 0.5},
                    "checkpoint": {"job_id": "j", "which": "latest"}}),
                "gamma",
            ),
            (json!({"kind": "train", "seed": -1}), "seed"),
            (
                json!({"kind": "eval", "rules": "kerb-train",
                    "checkpoint": {"job_id": "j", "which": "latest"}}),
                "rules",
            ),
            (
                json!({"kind": "train", "episodes": 1, "hyperparameters": {"episodes": 0}}),
                "episodes",
            ),
            (
                json!({"kind": "train", "submission_id": "é".repeat(129)}),
                "submission_id",
            ),
        ];
        for (body, name) in cases {
            assert_eq!(
                NewJob::parse(&body).unwrap_err().field(),
                Some(name),
                "{body}"
            );
        }
        assert_eq!(
            NewJob::parse(&json!([1])).unwrap_err(),
            SubmissionError::NotAnObject
        );
    }

    #[test]
    fn integral_floats_count_as_integers_and_null_is_refused() {
        let body = json!({"kind": "eval", "episodes": 3.0, "seed": 5.0,
            "checkpoint": {"job_id": "j", "which": 17477667252.0}});
        let job = NewJob::parse(&body).unwrap();
        assert_eq!((job.seed, job.total_episodes), (5, 3));
        assert_eq!(job.request, body, "the request is kept as sent");
        let JobSettings::Eval(e) = job.settings else {
            panic!("eval settings")
        };
        assert_eq!(e.checkpoint.which, CheckpointWhich::Episode(17477667252));
        let e = NewJob::parse(&json!({"kind": "train", "seed": 1.5})).unwrap_err();
        assert_eq!(e.field(), Some("seed"));
        let e = NewJob::parse(&json!({"kind": "train", "priority": null})).unwrap_err();
        assert_eq!(e.field(), Some("priority"));
        let h = NewJob::parse(&json!({"kind": "train", "hyperparameters": {"gamma": 1.0}}));
        assert!(h.is_ok(), "a float field still takes 1.0");
    }

    #[test]
    fn submission_ids_are_counted_in_characters() {
        let body = json!({"kind": "train", "submission_id": "é".repeat(128)});
        assert_eq!(
            NewJob::parse(&body).unwrap().submission_id.unwrap().len(),
            256
        );
    }

    #[test]
    fn settings_round_trip_through_json() {
        let job = NewJob::parse(&json!({"kind": "train", "preset": "seed"})).unwrap();
        let back = JobSettings::from_json(JobKind::Train, job.settings.to_json()).unwrap();
        assert_eq!(back, job.settings);
    }
}
