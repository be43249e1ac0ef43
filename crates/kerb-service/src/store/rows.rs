//! The rows the store reads and the values it answers with.

use super::super::jobs::{JobKind, JobStatus};
use kerb_agent::run::{CheckpointKind, EpisodeRecord, EpisodeRules, ReturnSummary};
use sqlx::FromRow;

/// A text column that holds an enum's name: the rows' enum fields are read through it
/// (`#[sqlx(try_from = "Name")]`) and parsed with the enum's `FromStr`, so each name stays
/// spelled once, in the enum's `#[strum(serialize_all = …)]`.
#[derive(sqlx::Type)]
#[sqlx(transparent)]
struct Name(String);

/// `TryFrom<Name>` for enums that parse their names (strum's `EnumString`).
macro_rules! parse_name {
    ($($name:ty),* $(,)?) => {$(
        impl TryFrom<Name> for $name {
            type Error = strum::ParseError;
            fn try_from(name: Name) -> Result<Self, Self::Error> {
                name.0.parse()
            }
        }
    )*};
}

parse_name!(JobKind, JobStatus, CheckpointKind, EpisodeRules);

/// One row of `jobs`.
#[derive(Clone, Debug, FromRow, PartialEq)]
pub struct JobRow {
    /// Id (UUID).
    pub id: String,
    /// What the job does.
    #[sqlx(try_from = "Name")]
    pub kind: JobKind,
    /// Where it is in its life.
    #[sqlx(try_from = "Name")]
    pub status: JobStatus,
    /// Higher runs first.
    pub priority: i64,
    /// The submitted body (JSON).
    pub request: String,
    /// Resolved settings (JSON).
    pub settings: String,
    /// Seed (bit-cast u64).
    pub seed: i64,
    /// Episode budget.
    pub total_episodes: i64,
    /// Client idempotency key.
    pub submission_id: Option<String>,
    /// Worker holding the lease.
    pub lease_owner: Option<String>,
    /// When the lease runs out.
    pub lease_expires_at: Option<String>,
    /// Last heartbeat.
    pub heartbeat_at: Option<String>,
    /// Times the job was claimed.
    pub attempts: i64,
    /// The fencing token of the current (or last) claim: it grows by one with every claim.
    pub lease_epoch: i64,
    /// 1 when a cancel was asked for.
    pub cancel_requested: i64,
    /// Distinct episodes stored.
    pub episodes_done: i64,
    /// Env frames so far.
    pub global_step: i64,
    /// Return of the highest-numbered episode.
    pub latest_return: Option<f64>,
    /// Best episode return.
    pub best_return: Option<f64>,
    /// Why it failed.
    pub error: Option<String>,
    /// When it last entered the queue.
    pub queued_at: String,
    /// First claim.
    pub started_at: Option<String>,
    /// When it reached a finished state.
    pub finished_at: Option<String>,
    /// Created.
    pub created_at: String,
    /// Last changed.
    pub updated_at: String,
}

/// One row of `checkpoints`.
#[derive(Clone, Debug, FromRow, PartialEq)]
pub struct CheckpointRow {
    /// Id (UUID), stable while the file is unchanged.
    pub id: String,
    /// Owning job.
    pub job_id: String,
    /// Which slot the file fills.
    #[sqlx(try_from = "Name")]
    pub kind: CheckpointKind,
    /// Episodes completed when written.
    pub episode: i64,
    /// Env frames when written.
    pub global_step: i64,
    /// File path.
    pub path: String,
    /// File size.
    pub size_bytes: i64,
    /// Evaluation mean return, if measured.
    pub eval_mean_return: Option<f64>,
    /// Written.
    pub created_at: String,
}

/// One row of `evaluations`.
#[derive(Clone, Debug, FromRow, PartialEq)]
pub struct EvaluationRow {
    /// Training episodes completed when it ran.
    pub episode: i64,
    /// Rules.
    #[sqlx(try_from = "Name")]
    pub rules: EpisodeRules,
    /// Episodes evaluated.
    pub count: i64,
    /// Max return.
    pub max_return: f64,
    /// Min return.
    pub min_return: f64,
    /// Mean return.
    pub mean_return: f64,
    /// Population std.
    pub std_return: f64,
    /// Population variance.
    pub variance_return: f64,
}

impl EvaluationRow {
    /// The statistics as the run core names them.
    pub fn summary(&self) -> ReturnSummary {
        ReturnSummary {
            count: self.count as u64,
            max: self.max_return,
            min: self.min_return,
            mean: self.mean_return,
            std: self.std_return,
            variance: self.variance_return,
        }
    }
}

#[derive(FromRow)]
pub(super) struct EpisodeRow {
    episode: i64,
    seed: i64,
    steps: i64,
    decisions: i64,
    episodic_return: f64,
    clipped_return: Option<f64>,
    tiles_visited: i64,
    total_tiles: i64,
    exploration_rate: f64,
    td_loss: Option<f64>,
    q_values: Option<f64>,
    global_step: i64,
    wall_time_s: f64,
    end_reason: String,
}

impl From<EpisodeRow> for EpisodeRecord {
    fn from(r: EpisodeRow) -> Self {
        EpisodeRecord {
            episode: r.episode as u64,
            seed: r.seed as u64,
            steps: r.steps as u64,
            decisions: r.decisions as u64,
            episodic_return: r.episodic_return,
            clipped_return: r.clipped_return,
            tiles_visited: r.tiles_visited as u64,
            total_tiles: r.total_tiles as u64,
            exploration_rate: r.exploration_rate,
            td_loss: r.td_loss,
            q_values: r.q_values,
            global_step: r.global_step as u64,
            wall_time_s: r.wall_time_s,
            end_reason: r.end_reason,
        }
    }
}

/// Throughput of a job's recent episodes.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RecentPace {
    /// Env frames in the window.
    pub steps: f64,
    /// Seconds in the window.
    pub seconds: f64,
    /// Episodes in the window.
    pub episodes: f64,
}

/// The outcome of inserting a submission.
#[derive(Debug)]
pub enum Inserted {
    /// A new job.
    Created(JobRow),
    /// The same `submission_id` and body were seen before.
    Existing(JobRow),
    /// The same `submission_id` with a different body.
    Conflict(JobRow),
}

/// Counts for `/metrics`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Totals {
    /// Jobs per status name.
    pub jobs_by_status: Vec<(JobStatus, i64)>,
    /// Stored episodes.
    pub episodes: i64,
    /// Env frames over all jobs.
    pub env_steps: i64,
}

/// A claim on a job, as a worker holds it: every write made on the job's behalf names it,
/// and the store refuses the write once the claim is no longer the job's current one.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Lease {
    /// The worker holding it.
    pub owner: String,
    /// The job's lease epoch when it was claimed.
    pub epoch: i64,
}

impl Lease {
    /// The lease a claimed row describes; `None` for a row nobody holds.
    pub fn of(row: &JobRow) -> Option<Lease> {
        row.lease_owner.as_ref().map(|owner| Lease {
            owner: owner.clone(),
            epoch: row.lease_epoch,
        })
    }
}

/// One row of `claims`: who held a job from when to when.
#[derive(Clone, Debug, FromRow, PartialEq)]
pub struct ClaimRow {
    /// The lease epoch the claim gave the job.
    pub epoch: i64,
    /// The worker.
    pub owner: String,
    /// When it claimed the job.
    pub claimed_at: String,
    /// When the lease ended (released, or expired); `None` while it is held.
    pub ended_at: Option<String>,
    /// The status a release left, or `expired`.
    pub outcome: Option<String>,
}

/// One row of `experiments`.
#[derive(Clone, Debug, FromRow, PartialEq)]
pub struct ExperimentRow {
    /// Id (UUID).
    pub id: String,
    /// The spec's name.
    pub name: String,
    /// The validated spec (JSON).
    pub spec: String,
    /// 1 once a cancel was asked for.
    pub cancel_requested: i64,
    /// Created.
    pub created_at: String,
    /// Last changed.
    pub updated_at: String,
}
