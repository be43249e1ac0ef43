//! The SQLite store (sqlx, runtime queries, embedded migrations). Every state change of a job
//! is one guarded `UPDATE`, so the lease protocol also holds with several worker processes on
//! one database. SQL is kept portable where that costs nothing (no SQLite-only functions).

use super::jobs::{CheckpointSlot, CheckpointWhich, JobKind, JobStatus, NewJob};
use chrono::{DateTime, Duration as ChronoDuration, SecondsFormat, Utc};
use kerb_agent::run::events::EvaluationRecord;
use kerb_agent::run::{
    CheckpointKind, CheckpointRecord, EpisodeRecord, EpisodeRules, ReturnSummary,
};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{FromRow, SqlitePool};
use std::path::Path;
use std::str::FromStr;
use std::time::Duration;
use thiserror::Error;

/// A store failure.
#[derive(Debug, Error)]
pub enum StoreError {
    /// The database refused or failed a statement.
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    /// Migrations could not be applied.
    #[error("migration error: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A stored value does not parse (only possible if the database was edited by hand).
    #[error("corrupt row: {0}")]
    Corrupt(String),
}

/// The embedded migrations.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../../migrations");

/// The current time in the stored timestamp format.
pub fn now() -> String {
    timestamp(Utc::now())
}

/// Formats a time as stored: fixed-width UTC with milliseconds, so text order is time order.
pub fn timestamp(t: DateTime<Utc>) -> String {
    t.to_rfc3339_opts(SecondsFormat::Millis, true)
}

fn later(by: Duration) -> String {
    timestamp(Utc::now() + ChronoDuration::milliseconds(by.as_millis() as i64))
}

/// One row of `jobs`.
#[derive(Clone, Debug, FromRow, PartialEq)]
pub struct JobRow {
    /// Id (UUID).
    pub id: String,
    /// What the job does.
    #[sqlx(try_from = "String")]
    pub kind: JobKind,
    /// Where it is in its life.
    #[sqlx(try_from = "String")]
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
    #[sqlx(try_from = "String")]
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
    #[sqlx(try_from = "String")]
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
struct EpisodeRow {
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

/// Handle to the database; cheap to clone.
#[derive(Clone, Debug)]
pub struct Store {
    pool: SqlitePool,
}

const JOB_COLUMNS: &str = "id, kind, status, priority, request, settings, seed, total_episodes, \
    submission_id, lease_owner, lease_expires_at, heartbeat_at, attempts, cancel_requested, \
    episodes_done, global_step, latest_return, best_return, error, queued_at, started_at, \
    finished_at, created_at, updated_at";

const CHECKPOINT_COLUMNS: &str =
    "id, job_id, kind, episode, global_step, path, size_bytes, eval_mean_return, created_at";

/// Builds a query whose text is assembled from the compile-time column lists above, never
/// from input.
fn sql(text: String) -> sqlx::AssertSqlSafe<String> {
    sqlx::AssertSqlSafe(text)
}

impl Store {
    /// Opens (creating if missing) the database in WAL mode and applies the migrations.
    pub async fn connect(url: &str) -> Result<Store, StoreError> {
        if let Some(path) = url.strip_prefix("sqlite://")
            && let Some(parent) = Path::new(path).parent()
            && !parent.as_os_str().is_empty()
        {
            std::fs::create_dir_all(parent)
                .map_err(|e| StoreError::Database(sqlx::Error::Io(e)))?;
        }
        let options = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(5))
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options)
            .await?;
        MIGRATOR.run(&pool).await?;
        Ok(Store { pool })
    }

    /// Whether the database answers and every embedded migration is applied.
    pub async fn ready(&self) -> Result<bool, StoreError> {
        let applied: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations WHERE success = TRUE")
                .fetch_one(&self.pool)
                .await?;
        Ok(applied as usize >= MIGRATOR.iter().count())
    }

    /// Closes the pool.
    pub async fn close(&self) {
        self.pool.close().await;
    }

    // ----- jobs -------------------------------------------------------------------------

    /// Stores a submission; a repeated `submission_id` returns the earlier job instead.
    pub async fn insert_job(&self, id: &str, job: &NewJob) -> Result<Inserted, StoreError> {
        if let Some(existing) = self.job_by_submission(job.submission_id.as_deref()).await? {
            return Ok(same_submission(existing, &job.request));
        }
        let now = now();
        let result = sqlx::query(
            "INSERT INTO jobs (id, kind, status, priority, request, settings, seed, \
             total_episodes, submission_id, queued_at, created_at, updated_at, seq) \
             VALUES (?, ?, 'queued', ?, ?, ?, ?, ?, ?, ?, ?, ?, \
                     (SELECT COALESCE(MAX(seq), 0) + 1 FROM jobs))",
        )
        .bind(id)
        .bind(<&str>::from(job.kind))
        .bind(job.priority)
        .bind(job.request.to_string())
        .bind(job.settings.to_json().to_string())
        .bind(job.seed as i64)
        .bind(job.total_episodes as i64)
        .bind(&job.submission_id)
        .bind(&now)
        .bind(&now)
        .bind(&now)
        .execute(&self.pool)
        .await;
        match result {
            Ok(_) => {}
            // Two identical submissions raced; the loser answers with the winner's job.
            Err(sqlx::Error::Database(e)) if e.is_unique_violation() => {
                if let Some(existing) = self.job_by_submission(job.submission_id.as_deref()).await?
                {
                    return Ok(same_submission(existing, &job.request));
                }
                return Err(StoreError::Database(sqlx::Error::Database(e)));
            }
            Err(e) => return Err(e.into()),
        }
        let row = self.job(id).await?;
        row.map(Inserted::Created)
            .ok_or_else(|| StoreError::Corrupt(format!("job {id} vanished after insert")))
    }

    async fn job_by_submission(
        &self,
        submission_id: Option<&str>,
    ) -> Result<Option<JobRow>, StoreError> {
        let Some(sid) = submission_id else {
            return Ok(None);
        };
        let q = sql(format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE submission_id = ?"
        ));
        Ok(sqlx::query_as(q)
            .bind(sid)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// One job.
    pub async fn job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        let q = sql(format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = ?"));
        Ok(sqlx::query_as(q)
            .bind(id)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// Jobs newest first, optionally filtered, after the job `cursor` (keyset pagination).
    /// `Ok(None)` when the cursor names no job.
    pub async fn list_jobs(
        &self,
        status: Option<JobStatus>,
        kind: Option<JobKind>,
        limit: i64,
        cursor: Option<&str>,
    ) -> Result<Option<Vec<JobRow>>, StoreError> {
        let anchor = match cursor {
            Some(c) => match self.job_seq(c).await? {
                Some(seq) => Some(seq),
                None => return Ok(None),
            },
            None => None,
        };
        let q = sql(format!(
            "SELECT {JOB_COLUMNS} FROM jobs \
             WHERE (? IS NULL OR status = ?) AND (? IS NULL OR kind = ?) \
               AND (? IS NULL OR seq < ?) \
             ORDER BY seq DESC LIMIT ?"
        ));
        let rows = sqlx::query_as(q)
            .bind(status.map(<&str>::from))
            .bind(status.map(<&str>::from))
            .bind(kind.map(<&str>::from))
            .bind(kind.map(<&str>::from))
            .bind(anchor)
            .bind(anchor)
            .bind(limit)
            .fetch_all(&self.pool)
            .await?;
        Ok(Some(rows))
    }

    async fn job_seq(&self, id: &str) -> Result<Option<i64>, StoreError> {
        Ok(sqlx::query_scalar("SELECT seq FROM jobs WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// Every job, oldest first (for the CSV export).
    pub async fn all_jobs(&self) -> Result<Vec<JobRow>, StoreError> {
        let q = sql(format!("SELECT {JOB_COLUMNS} FROM jobs ORDER BY seq"));
        Ok(sqlx::query_as(q).fetch_all(&self.pool).await?)
    }

    /// Claims the next queued job for `owner`: highest priority, then oldest in the queue.
    /// One statement, so two workers can never claim the same job.
    pub async fn claim_next(
        &self,
        owner: &str,
        lease: Duration,
    ) -> Result<Option<JobRow>, StoreError> {
        let now = now();
        let q = sql(format!(
            "UPDATE jobs SET status = 'running', lease_owner = ?, lease_expires_at = ?, \
               heartbeat_at = ?, attempts = attempts + 1, started_at = COALESCE(started_at, ?), \
               updated_at = ? \
             WHERE id = (SELECT id FROM jobs WHERE status = 'queued' \
                         ORDER BY priority DESC, queued_at, seq LIMIT 1) \
               AND status = 'queued' \
             RETURNING {JOB_COLUMNS}"
        ));
        Ok(sqlx::query_as(q)
            .bind(owner)
            .bind(later(lease))
            .bind(&now)
            .bind(&now)
            .bind(&now)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// Extends `owner`'s lease on a job; false when the lease is no longer ours.
    pub async fn heartbeat(
        &self,
        id: &str,
        owner: &str,
        lease: Duration,
    ) -> Result<bool, StoreError> {
        let now = now();
        let done = sqlx::query(
            "UPDATE jobs SET lease_expires_at = ?, heartbeat_at = ?, updated_at = ? \
             WHERE id = ? AND lease_owner = ? AND status = 'running'",
        )
        .bind(later(lease))
        .bind(&now)
        .bind(&now)
        .bind(id)
        .bind(owner)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Puts running jobs whose lease ran out back in the queue; returns their ids.
    pub async fn reclaim_expired(&self) -> Result<Vec<String>, StoreError> {
        let now = now();
        let ids = sqlx::query_scalar(
            "UPDATE jobs SET status = 'queued', lease_owner = NULL, lease_expires_at = NULL, \
               updated_at = ? \
             WHERE status = 'running' AND lease_expires_at < ? RETURNING id",
        )
        .bind(&now)
        .bind(&now)
        .fetch_all(&self.pool)
        .await?;
        Ok(ids)
    }

    /// Ids of `owner`'s running jobs with a cancel request (set by any process).
    pub async fn cancel_requests(&self, owner: &str) -> Result<Vec<String>, StoreError> {
        Ok(sqlx::query_scalar(
            "SELECT id FROM jobs WHERE lease_owner = ? AND status = 'running' \
             AND cancel_requested = 1",
        )
        .bind(owner)
        .fetch_all(&self.pool)
        .await?)
    }

    /// Releases `owner`'s lease, leaving the job `status` (queued on shutdown, or finished).
    /// False when the lease was lost meanwhile, in which case nothing changes.
    pub async fn release(
        &self,
        id: &str,
        owner: &str,
        status: JobStatus,
        error: Option<&str>,
    ) -> Result<bool, StoreError> {
        let now = now();
        let finished_at = status.is_finished().then(|| now.clone());
        let done = sqlx::query(
            "UPDATE jobs SET status = ?, error = ?, lease_owner = NULL, lease_expires_at = NULL, \
               finished_at = ?, updated_at = ? \
             WHERE id = ? AND lease_owner = ? AND status = 'running'",
        )
        .bind(<&str>::from(status))
        .bind(error)
        .bind(finished_at)
        .bind(&now)
        .bind(id)
        .bind(owner)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Cancels a queued job at once, or flags a running one. `None` when the job is finished
    /// or unknown.
    pub async fn request_cancel(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        let now = now();
        let q = sql(format!(
            "UPDATE jobs SET \
               status = CASE WHEN status = 'queued' THEN 'cancelled' ELSE status END, \
               finished_at = CASE WHEN status = 'queued' THEN ? ELSE finished_at END, \
               cancel_requested = 1, updated_at = ? \
             WHERE id = ? AND status IN ('queued', 'running') RETURNING {JOB_COLUMNS}"
        ));
        Ok(sqlx::query_as(q)
            .bind(&now)
            .bind(&now)
            .bind(id)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// Re-queues a cancelled or failed training job. `None` when it is not one.
    pub async fn resume(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        let now = now();
        let q = sql(format!(
            "UPDATE jobs SET status = 'queued', cancel_requested = 0, error = NULL, \
               finished_at = NULL, queued_at = ?, updated_at = ? \
             WHERE id = ? AND kind = 'train' AND status IN ('cancelled', 'failed') \
             RETURNING {JOB_COLUMNS}"
        ));
        Ok(sqlx::query_as(q)
            .bind(&now)
            .bind(&now)
            .bind(id)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// Deletes a finished job and its rows. False when it is not finished (or unknown).
    pub async fn delete_finished(&self, id: &str) -> Result<bool, StoreError> {
        let done = sqlx::query(
            "DELETE FROM jobs WHERE id = ? AND status IN ('succeeded', 'failed', 'cancelled')",
        )
        .bind(id)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    // ----- run events -------------------------------------------------------------------

    /// Stores an episode exactly once (a re-report replaces it) and updates the job's progress.
    pub async fn upsert_episode(&self, job_id: &str, e: &EpisodeRecord) -> Result<(), StoreError> {
        let now = now();
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        sqlx::query(
            "INSERT INTO episodes (job_id, episode, seed, steps, decisions, episodic_return, \
               clipped_return, tiles_visited, total_tiles, exploration_rate, td_loss, q_values, \
               global_step, wall_time_s, end_reason, created_at, updated_at) \
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) \
             ON CONFLICT (job_id, episode) DO UPDATE SET seed = excluded.seed, \
               steps = excluded.steps, decisions = excluded.decisions, \
               episodic_return = excluded.episodic_return, \
               clipped_return = excluded.clipped_return, tiles_visited = excluded.tiles_visited, \
               total_tiles = excluded.total_tiles, exploration_rate = excluded.exploration_rate, \
               td_loss = excluded.td_loss, q_values = excluded.q_values, \
               global_step = excluded.global_step, wall_time_s = excluded.wall_time_s, \
               end_reason = excluded.end_reason, updated_at = excluded.updated_at",
        )
        .bind(job_id)
        .bind(e.episode as i64)
        .bind(e.seed as i64)
        .bind(e.steps as i64)
        .bind(e.decisions as i64)
        .bind(e.episodic_return)
        .bind(e.clipped_return)
        .bind(e.tiles_visited as i64)
        .bind(e.total_tiles as i64)
        .bind(e.exploration_rate)
        .bind(e.td_loss)
        .bind(e.q_values)
        .bind(e.global_step as i64)
        .bind(e.wall_time_s)
        .bind(&e.end_reason)
        .bind(&now)
        .bind(&now)
        .execute(&mut *tx)
        .await?;
        sqlx::query(
            "UPDATE jobs SET \
               episodes_done = (SELECT COUNT(*) FROM episodes WHERE job_id = ?), \
               global_step = ?, latest_return = ?, \
               best_return = (SELECT MAX(episodic_return) FROM episodes WHERE job_id = ?), \
               updated_at = ? \
             WHERE id = ?",
        )
        .bind(job_id)
        .bind(e.global_step as i64)
        .bind(e.episodic_return)
        .bind(job_id)
        .bind(&now)
        .bind(job_id)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(())
    }

    /// Records a written checkpoint. The `latest` and `best` files are overwritten in place,
    /// so their older rows go; periodic ones accumulate.
    pub async fn record_checkpoint(
        &self,
        job_id: &str,
        c: &CheckpointRecord,
    ) -> Result<CheckpointRow, StoreError> {
        let now = now();
        let kind = <&str>::from(c.kind);
        let size = std::fs::metadata(&c.path)
            .map(|m| m.len() as i64)
            .unwrap_or(0);
        let id = uuid::Uuid::new_v4().to_string();
        let mut tx = self.pool.begin_with("BEGIN IMMEDIATE").await?;
        if c.kind != CheckpointKind::Periodic {
            sqlx::query("DELETE FROM checkpoints WHERE job_id = ? AND kind = ?")
                .bind(job_id)
                .bind(kind)
                .execute(&mut *tx)
                .await?;
        }
        let q = sql(format!(
            "INSERT INTO checkpoints (id, job_id, kind, episode, global_step, path, size_bytes, \
               eval_mean_return, created_at, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?) \
             ON CONFLICT (job_id, kind, episode) DO UPDATE SET global_step = excluded.global_step, \
               path = excluded.path, size_bytes = excluded.size_bytes, \
               eval_mean_return = excluded.eval_mean_return, updated_at = excluded.updated_at \
             RETURNING {CHECKPOINT_COLUMNS}"
        ));
        let row = sqlx::query_as(q)
            .bind(&id)
            .bind(job_id)
            .bind(kind)
            .bind(c.episode as i64)
            .bind(c.global_step as i64)
            .bind(c.path.to_string_lossy().into_owned())
            .bind(size)
            .bind(c.eval_mean_return)
            .bind(&now)
            .bind(&now)
            .fetch_one(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(row)
    }

    /// Stores an evaluation summary once per (job, episode, rules).
    pub async fn upsert_evaluation(
        &self,
        job_id: &str,
        e: &EvaluationRecord,
    ) -> Result<(), StoreError> {
        let now = now();
        let s = &e.summary;
        sqlx::query(
            "INSERT INTO evaluations (job_id, episode, rules, count, max_return, min_return, \
               mean_return, std_return, variance_return, created_at, updated_at) \
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) \
             ON CONFLICT (job_id, episode, rules) DO UPDATE SET count = excluded.count, \
               max_return = excluded.max_return, min_return = excluded.min_return, \
               mean_return = excluded.mean_return, std_return = excluded.std_return, \
               variance_return = excluded.variance_return, updated_at = excluded.updated_at",
        )
        .bind(job_id)
        .bind(e.episode as i64)
        .bind(<&str>::from(e.rules))
        .bind(s.count as i64)
        .bind(s.max)
        .bind(s.min)
        .bind(s.mean)
        .bind(s.std)
        .bind(s.variance)
        .bind(&now)
        .bind(&now)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    // ----- reads ------------------------------------------------------------------------

    /// A job's episodes in order.
    pub async fn episodes(&self, job_id: &str) -> Result<Vec<EpisodeRecord>, StoreError> {
        let rows: Vec<EpisodeRow> = sqlx::query_as(
            "SELECT episode, seed, steps, decisions, episodic_return, clipped_return, \
               tiles_visited, total_tiles, exploration_rate, td_loss, q_values, global_step, \
               wall_time_s, end_reason FROM episodes WHERE job_id = ? ORDER BY episode",
        )
        .bind(job_id)
        .fetch_all(&self.pool)
        .await?;
        Ok(rows.into_iter().map(EpisodeRecord::from).collect())
    }

    /// Frames, seconds and count of a job's last `window` episodes.
    pub async fn recent_pace(&self, job_id: &str, window: i64) -> Result<RecentPace, StoreError> {
        let (steps, seconds, episodes): (Option<f64>, Option<f64>, i64) = sqlx::query_as(
            "SELECT SUM(steps * 1.0), SUM(wall_time_s), COUNT(*) FROM \
               (SELECT steps, wall_time_s FROM episodes WHERE job_id = ? \
                ORDER BY episode DESC LIMIT ?) AS recent",
        )
        .bind(job_id)
        .bind(window)
        .fetch_one(&self.pool)
        .await?;
        Ok(RecentPace {
            steps: steps.unwrap_or(0.0),
            seconds: seconds.unwrap_or(0.0),
            episodes: episodes as f64,
        })
    }

    /// A job's checkpoints, oldest first.
    pub async fn checkpoints(&self, job_id: &str) -> Result<Vec<CheckpointRow>, StoreError> {
        let q = sql(format!(
            "SELECT {CHECKPOINT_COLUMNS} FROM checkpoints WHERE job_id = ? ORDER BY episode, kind"
        ));
        Ok(sqlx::query_as(q).bind(job_id).fetch_all(&self.pool).await?)
    }

    /// One checkpoint.
    pub async fn checkpoint(&self, id: &str) -> Result<Option<CheckpointRow>, StoreError> {
        let q = sql(format!(
            "SELECT {CHECKPOINT_COLUMNS} FROM checkpoints WHERE id = ?"
        ));
        Ok(sqlx::query_as(q)
            .bind(id)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// The checkpoint a reference names: a slot, or any checkpoint written at that episode.
    pub async fn find_checkpoint(
        &self,
        job_id: &str,
        which: &CheckpointWhich,
    ) -> Result<Option<CheckpointRow>, StoreError> {
        let (kind, episode) = match which {
            CheckpointWhich::Slot(CheckpointSlot::Latest) => (Some("latest"), None),
            CheckpointWhich::Slot(CheckpointSlot::Best) => (Some("best"), None),
            CheckpointWhich::Episode(n) => (None, Some(*n as i64)),
        };
        let q = sql(format!(
            "SELECT {CHECKPOINT_COLUMNS} FROM checkpoints WHERE job_id = ? \
               AND (? IS NULL OR kind = ?) AND (? IS NULL OR episode = ?) \
             ORDER BY episode DESC, kind LIMIT 1"
        ));
        Ok(sqlx::query_as(q)
            .bind(job_id)
            .bind(kind)
            .bind(kind)
            .bind(episode)
            .bind(episode)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// A job's evaluations, in training order.
    pub async fn evaluations(&self, job_id: &str) -> Result<Vec<EvaluationRow>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT episode, rules, count, max_return, min_return, mean_return, std_return, \
               variance_return FROM evaluations WHERE job_id = ? ORDER BY episode, rules",
        )
        .bind(job_id)
        .fetch_all(&self.pool)
        .await?)
    }

    /// Counts for `/metrics`.
    pub async fn totals(&self) -> Result<Totals, StoreError> {
        let counts: Vec<(String, i64)> =
            sqlx::query_as("SELECT status, COUNT(*) FROM jobs GROUP BY status ORDER BY status")
                .fetch_all(&self.pool)
                .await?;
        let jobs_by_status = counts
            .into_iter()
            .map(|(status, n)| {
                let parsed = JobStatus::try_from(status.clone());
                parsed
                    .map(|s| (s, n))
                    .map_err(|_| StoreError::Corrupt(format!("a job's status is `{status}`")))
            })
            .collect::<Result<_, _>>()?;
        let (episodes, env_steps): (i64, Option<i64>) =
            sqlx::query_as("SELECT (SELECT COUNT(*) FROM episodes), SUM(global_step) FROM jobs")
                .fetch_one(&self.pool)
                .await?;
        Ok(Totals {
            jobs_by_status,
            episodes,
            env_steps: env_steps.unwrap_or(0),
        })
    }
}

fn same_submission(existing: JobRow, request: &serde_json::Value) -> Inserted {
    let stored: Option<serde_json::Value> = serde_json::from_str(&existing.request).ok();
    if stored.as_ref() == Some(request) {
        Inserted::Existing(existing)
    } else {
        Inserted::Conflict(existing)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    async fn store() -> (tempfile::TempDir, Store) {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("t.db").display());
        (dir, Store::connect(&url).await.unwrap())
    }

    fn train_job(priority: i64) -> NewJob {
        let mut job = NewJob::parse(&json!({"kind": "train", "episodes": 2})).unwrap();
        job.priority = priority;
        job
    }

    fn episode(n: u64, ret: f64) -> EpisodeRecord {
        EpisodeRecord {
            episode: n,
            seed: n,
            steps: 10,
            decisions: 5,
            episodic_return: ret,
            clipped_return: None,
            tiles_visited: 1,
            total_tiles: 300,
            exploration_rate: 0.5,
            td_loss: Some(0.1),
            q_values: None,
            global_step: 10 * (n + 1),
            wall_time_s: 0.5,
            end_reason: "truncated".into(),
        }
    }

    #[tokio::test]
    async fn claims_follow_priority_then_fifo_and_are_exclusive() {
        let (_dir, store) = store().await;
        for (id, p) in [("a", 0), ("b", 5), ("c", 0)] {
            store.insert_job(id, &train_job(p)).await.unwrap();
        }
        let lease = Duration::from_secs(30);
        let order: Vec<String> = [
            store.claim_next("w1", lease).await.unwrap(),
            store.claim_next("w2", lease).await.unwrap(),
            store.claim_next("w1", lease).await.unwrap(),
        ]
        .into_iter()
        .map(|r| r.unwrap().id)
        .collect();
        assert_eq!(order, ["b", "a", "c"]);
        assert!(store.claim_next("w1", lease).await.unwrap().is_none());
        assert!(
            !store.heartbeat("a", "w1", lease).await.unwrap(),
            "a belongs to w2"
        );
        assert!(store.heartbeat("a", "w2", lease).await.unwrap());
    }

    #[tokio::test]
    async fn expired_leases_are_reclaimed_and_count_attempts() {
        let (_dir, store) = store().await;
        store.insert_job("a", &train_job(0)).await.unwrap();
        store
            .claim_next("dead", Duration::from_millis(1))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert_eq!(store.reclaim_expired().await.unwrap(), ["a"]);
        let row = store
            .claim_next("w2", Duration::from_secs(30))
            .await
            .unwrap()
            .unwrap();
        assert_eq!((row.attempts, row.lease_owner.as_deref()), (2, Some("w2")));
        // The dead worker can no longer finish it.
        assert!(
            !store
                .release("a", "dead", JobStatus::Succeeded, None)
                .await
                .unwrap()
        );
    }

    #[tokio::test]
    async fn episodes_are_stored_once_and_progress_follows() {
        let (_dir, store) = store().await;
        store.insert_job("a", &train_job(0)).await.unwrap();
        store.upsert_episode("a", &episode(0, 1.0)).await.unwrap();
        store.upsert_episode("a", &episode(1, 5.0)).await.unwrap();
        store.upsert_episode("a", &episode(1, 3.0)).await.unwrap();
        let eps = store.episodes("a").await.unwrap();
        assert_eq!(eps, [episode(0, 1.0), episode(1, 3.0)]);
        let row = store.job("a").await.unwrap().unwrap();
        assert_eq!((row.episodes_done, row.best_return), (2, Some(3.0)));
    }

    #[tokio::test]
    async fn submission_ids_are_idempotent() {
        let (_dir, store) = store().await;
        let mut job = train_job(0);
        job.submission_id = Some("s".into());
        assert!(matches!(
            store.insert_job("a", &job).await.unwrap(),
            Inserted::Created(_)
        ));
        assert!(
            matches!(store.insert_job("b", &job).await.unwrap(), Inserted::Existing(r) if r.id == "a")
        );
        job.request = json!({"kind": "train", "episodes": 9});
        assert!(matches!(
            store.insert_job("c", &job).await.unwrap(),
            Inserted::Conflict(_)
        ));
    }

    #[tokio::test]
    async fn cancel_resume_and_delete_respect_state() {
        let (_dir, store) = store().await;
        store.insert_job("a", &train_job(0)).await.unwrap();
        let row = store.request_cancel("a").await.unwrap().unwrap();
        assert_eq!(row.status, JobStatus::Cancelled);
        assert!(store.request_cancel("a").await.unwrap().is_none());
        assert_eq!(
            store.resume("a").await.unwrap().unwrap().status,
            JobStatus::Queued
        );
        assert!(!store.delete_finished("a").await.unwrap());
        store.request_cancel("a").await.unwrap();
        assert!(store.delete_finished("a").await.unwrap());
        assert!(store.job("a").await.unwrap().is_none());
    }

    #[tokio::test]
    async fn latest_checkpoint_rows_are_replaced() {
        let (dir, store) = store().await;
        store.insert_job("a", &train_job(0)).await.unwrap();
        let path = dir.path().join("latest.safetensors");
        std::fs::write(&path, b"12345").unwrap();
        for episode in [1, 2] {
            let record = CheckpointRecord {
                kind: CheckpointKind::Latest,
                episode,
                global_step: 10,
                path: path.clone(),
                eval_mean_return: None,
            };
            store.record_checkpoint("a", &record).await.unwrap();
        }
        let rows = store.checkpoints("a").await.unwrap();
        assert_eq!(rows.len(), 1);
        assert_eq!((rows[0].episode, rows[0].size_bytes), (2, 5));
        let found = store
            .find_checkpoint("a", &CheckpointWhich::Slot(CheckpointSlot::Latest))
            .await
            .unwrap();
        assert_eq!(found.map(|r| r.id), Some(rows[0].id.clone()));
    }
}
