//! The job store: SQLite (one file, the embedded default) or PostgreSQL (one server for a
//! fleet of workers), through sqlx's `Any` driver with runtime queries and embedded
//! migrations per backend ([`backend`]).
//!
//! Every state change of a job is one guarded statement, so the lease protocol holds with any
//! number of worker processes on one database: a claim takes the next queued job and gives it
//! a new **lease epoch**; heartbeats, releases and every row a run writes (episodes,
//! checkpoints, evaluations) name the [`Lease`] they act under, and the database applies them
//! only while that lease is the job's current, unexpired one ([`Store::fence`]). A worker that
//! lost its lease, because it froze past the expiry or another worker took the job over,
//! writes nothing more, whatever it still believes. Claims are kept in `claims`, so who held a
//! job when can be checked afterwards.
//!
//! Every time in those statements is the database's ([`Backend::now`]): a worker's own clock
//! sets no lease, heartbeat or expiry, so a machine whose clock is wrong neither takes live
//! jobs over nor holds its own past their end.

mod backend;
mod experiments;
mod housekeeping;
mod records;
mod rows;
#[cfg(test)]
mod tests;

pub use backend::{Backend, redacted};
pub use housekeeping::ArtifactReferences;
pub use rows::{
    CheckpointRow, ClaimRow, EvaluationRow, ExperimentRow, Inserted, JobRow, Lease, RecentPace,
    Totals,
};

use super::jobs::{JobKind, JobStatus, NewJob};
use sqlx::any::AnyPoolOptions;
use sqlx::{AnyConnection, AnyPool, Executor};
use std::path::Path;
use std::time::Duration;
use thiserror::Error;

/// A store failure.
#[derive(Debug, Error)]
pub enum StoreError {
    /// The URL names no database kerb can use.
    #[error("{0}")]
    UnsupportedUrl(String),
    /// The database refused or failed a statement.
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    /// Migrations could not be applied.
    #[error("migration error: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The write was refused: the lease it named is no longer the job's current one.
    #[error("job {job_id}: the lease of epoch {epoch} is no longer held")]
    LeaseLost {
        /// The job.
        job_id: String,
        /// The epoch the writer held.
        epoch: i64,
    },
    /// A stored value does not parse (only possible if the database was edited by hand).
    #[error("corrupt row: {0}")]
    Corrupt(String),
}

impl StoreError {
    /// Whether the failure is the database being out of reach (down, restarting, the
    /// network gone), which retrying later can cure, rather than a statement it refused.
    pub fn is_transient(&self) -> bool {
        let StoreError::Database(e) = self else {
            return false;
        };
        match e {
            sqlx::Error::Io(_)
            | sqlx::Error::Tls(_)
            | sqlx::Error::Protocol(_)
            | sqlx::Error::PoolTimedOut
            | sqlx::Error::WorkerCrashed => true,
            // PostgreSQL's connection exceptions (class 08) and shutdown or start-up
            // refusals (57P01 to 57P03).
            sqlx::Error::Database(db) => db.code().is_some_and(|code| {
                code.starts_with("08") || matches!(code.as_ref(), "57P01" | "57P02" | "57P03")
            }),
            _ => false,
        }
    }
}

/// A lease length as the milliseconds [`Backend::later`] adds.
fn millis(length: Duration) -> i64 {
    i64::try_from(length.as_millis()).unwrap_or(i64::MAX)
}

/// How long opening a connection may take before the store reports the database
/// unreachable, rather than hanging a start or a request.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// Handle to the database; cheap to clone.
#[derive(Clone, Debug)]
pub struct Store {
    pool: AnyPool,
    backend: Backend,
}

/// The columns of [`JobRow`], as [`Backend::columns`] reads them.
const JOB_COLUMNS: &str = "id, kind, status, priority, request, settings, seed, total_episodes, \
    submission_id, lease_owner, lease_expires_at, heartbeat_at, attempts, lease_epoch, \
    cancel_requested, episodes_done, global_step, latest_return, best_return, error, queued_at, \
    started_at, finished_at, created_at, updated_at";

/// Builds a query whose text is assembled from compile-time pieces (column lists, a
/// backend's clauses), never from input.
fn sql(text: String) -> sqlx::AssertSqlSafe<String> {
    sqlx::AssertSqlSafe(text)
}

impl Store {
    /// Opens the database a URL names and applies its migrations. A SQLite file (and its
    /// directory) is created if missing and runs in WAL mode; a PostgreSQL database must
    /// exist. An unreachable server fails after [`CONNECT_TIMEOUT`], with the cause.
    pub async fn connect(url: &str) -> Result<Store, StoreError> {
        sqlx::any::install_default_drivers();
        let backend = Backend::of_url(url)?;
        let url = match backend {
            Backend::Sqlite => sqlite_url(url)?,
            Backend::Postgres => url.to_string(),
        };
        let pool = AnyPoolOptions::new()
            .max_connections(match backend {
                Backend::Sqlite => 4,
                Backend::Postgres => 8,
            })
            .acquire_timeout(CONNECT_TIMEOUT)
            .after_connect(move |connection, _| {
                Box::pin(async move { prepare_connection(connection, backend).await })
            })
            .connect(&url)
            .await?;
        backend.migrator().run(&pool).await?;
        Ok(Store { pool, backend })
    }

    /// Which database this is.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// Whether the database answers and every embedded migration is applied.
    pub async fn ready(&self) -> Result<bool, StoreError> {
        let applied: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations WHERE success = TRUE")
                .fetch_one(&self.pool)
                .await?;
        Ok(applied as usize >= self.backend.migrator().iter().count())
    }

    /// Closes the pool.
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// The columns of [`JobRow`] for this backend's `SELECT` or `RETURNING`.
    fn job_columns(&self) -> String {
        self.backend.columns(JOB_COLUMNS)
    }

    async fn begin_write(&self) -> Result<sqlx::Transaction<'static, sqlx::Any>, StoreError> {
        Ok(self.pool.begin_with(self.backend.begin_write()).await?)
    }

    // ----- jobs -------------------------------------------------------------------------

    /// Stores a submission; a repeated `submission_id` returns the earlier job instead.
    pub async fn insert_job(&self, id: &str, job: &NewJob) -> Result<Inserted, StoreError> {
        if let Some(existing) = self.job_by_submission(job.submission_id.as_deref()).await? {
            return Ok(same_submission(existing, &job.request));
        }
        let (now, seq) = (self.backend.now(), self.backend.next_seq());
        let q = sql(format!(
            "INSERT INTO jobs (id, kind, status, priority, request, settings, seed, \
             total_episodes, submission_id, experiment_id, queued_at, created_at, updated_at, \
             seq) VALUES ($1, $2, 'queued', $3, $4, $5, $6, $7, $8, $9, {now}, {now}, {now}, \
             {seq})"
        ));
        let result = sqlx::query(q)
            .bind(id)
            .bind(<&str>::from(job.kind))
            .bind(job.priority)
            .bind(job.request.to_string())
            .bind(job.settings.to_json().to_string())
            .bind(job.seed as i64)
            .bind(job.total_episodes as i64)
            .bind(&job.submission_id)
            .bind(&job.experiment_id)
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
            "SELECT {} FROM jobs WHERE submission_id = $1",
            self.job_columns()
        ));
        Ok(sqlx::query_as(q)
            .bind(sid)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// One job.
    pub async fn job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        let q = sql(format!(
            "SELECT {} FROM jobs WHERE id = $1",
            self.job_columns()
        ));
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
            "SELECT {} FROM jobs \
             WHERE ($1 IS NULL OR status = $1) AND ($2 IS NULL OR kind = $2) \
               AND ($3 IS NULL OR seq < $3) \
             ORDER BY seq DESC LIMIT $4",
            self.job_columns()
        ));
        let rows = sqlx::query_as(q)
            .bind(status.map(<&str>::from))
            .bind(kind.map(<&str>::from))
            .bind(anchor)
            .bind(limit)
            .fetch_all(&self.pool)
            .await?;
        Ok(Some(rows))
    }

    async fn job_seq(&self, id: &str) -> Result<Option<i64>, StoreError> {
        Ok(sqlx::query_scalar("SELECT seq FROM jobs WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// Every job, oldest first (for the CSV export).
    pub async fn all_jobs(&self) -> Result<Vec<JobRow>, StoreError> {
        let q = sql(format!(
            "SELECT {} FROM jobs ORDER BY seq",
            self.job_columns()
        ));
        Ok(sqlx::query_as(q).fetch_all(&self.pool).await?)
    }

    // ----- leases -----------------------------------------------------------------------

    /// Claims the next queued job for `owner`: highest priority, then oldest in the queue.
    /// The job's lease epoch grows by one and the claim is recorded, in one transaction; two
    /// workers can never claim the same job (on PostgreSQL, concurrent claims skip each
    /// other's rows rather than wait on them).
    pub async fn claim_next(
        &self,
        owner: &str,
        lease: Duration,
    ) -> Result<Option<JobRow>, StoreError> {
        let (now, expiry) = (self.backend.now(), self.backend.later("$2"));
        let mut tx = self.begin_write().await?;
        let q = sql(format!(
            "UPDATE jobs SET status = 'running', lease_owner = $1, lease_expires_at = {expiry}, \
               heartbeat_at = {now}, attempts = attempts + 1, lease_epoch = lease_epoch + 1, \
               started_at = COALESCE(started_at, {now}), updated_at = {now} \
             WHERE id = (SELECT id FROM jobs WHERE status = 'queued' \
                         ORDER BY priority DESC, queued_at, seq LIMIT 1 {}) \
               AND status = 'queued' \
             RETURNING {}",
            self.backend.skip_locked(),
            self.job_columns()
        ));
        let claimed: Option<JobRow> = sqlx::query_as(q)
            .bind(owner)
            .bind(millis(lease))
            .fetch_optional(&mut *tx)
            .await?;
        if let Some(row) = &claimed {
            sqlx::query(sql(format!(
                "INSERT INTO claims (job_id, epoch, owner, claimed_at) VALUES ($1, $2, $3, {now})"
            )))
            .bind(&row.id)
            .bind(row.lease_epoch)
            .bind(owner)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(claimed)
    }

    /// Extends a lease; false when it is no longer held (taken over, or already expired: an
    /// expired lease is not revived, since another worker may be about to claim the job).
    pub async fn heartbeat(
        &self,
        id: &str,
        lease: &Lease,
        length: Duration,
    ) -> Result<bool, StoreError> {
        let (now, expiry) = (self.backend.now(), self.backend.later("$1"));
        let done = sqlx::query(sql(format!(
            "UPDATE jobs SET lease_expires_at = {expiry}, heartbeat_at = {now}, \
               updated_at = {now} \
             WHERE id = $2 AND lease_owner = $3 AND lease_epoch = $4 AND status = 'running' \
               AND lease_expires_at > {now}"
        )))
        .bind(millis(length))
        .bind(id)
        .bind(&lease.owner)
        .bind(lease.epoch)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Puts running jobs whose lease ran out back in the queue, ending their claims at the
    /// moment the lease expired; returns their ids.
    pub async fn reclaim_expired(&self) -> Result<Vec<String>, StoreError> {
        let now = self.backend.now();
        let mut tx = self.begin_write().await?;
        // A row another connection holds locked is left for a later round: its writer may be
        // a frozen process in the middle of a transaction, and waiting on it would stall this
        // one's every tick (the server ends such a transaction after
        // IDLE_IN_TRANSACTION_TIMEOUT).
        let expired: Vec<String> = sqlx::query_scalar(sql(format!(
            "SELECT id FROM jobs WHERE status = 'running' AND lease_expires_at < {now} {}",
            self.backend.skip_locked()
        )))
        .fetch_all(&mut *tx)
        .await?;
        for id in &expired {
            sqlx::query(
                "UPDATE claims SET outcome = 'expired', ended_at = \
                   (SELECT lease_expires_at FROM jobs WHERE jobs.id = claims.job_id) \
                 WHERE job_id = $1 AND ended_at IS NULL \
                   AND epoch = (SELECT lease_epoch FROM jobs WHERE jobs.id = $1)",
            )
            .bind(id)
            .execute(&mut *tx)
            .await?;
            sqlx::query(sql(format!(
                "UPDATE jobs SET status = 'queued', lease_owner = NULL, \
                   lease_expires_at = NULL, updated_at = {now} WHERE id = $1"
            )))
            .bind(id)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(expired)
    }

    /// Ids of `owner`'s running jobs with a cancel request (set by any process).
    pub async fn cancel_requests(&self, owner: &str) -> Result<Vec<String>, StoreError> {
        Ok(sqlx::query_scalar(
            "SELECT id FROM jobs WHERE lease_owner = $1 AND status = 'running' \
             AND cancel_requested = 1",
        )
        .bind(owner)
        .fetch_all(&self.pool)
        .await?)
    }

    /// Ends a lease, leaving the job `status` (queued on shutdown, or finished). False when
    /// the lease was lost meanwhile, in which case nothing changes.
    pub async fn release(
        &self,
        id: &str,
        lease: &Lease,
        status: JobStatus,
        error: Option<&str>,
    ) -> Result<bool, StoreError> {
        let now = self.backend.now();
        let mut tx = self.begin_write().await?;
        if !self.fence(&mut tx, id, lease).await? {
            return Ok(false);
        }
        sqlx::query(sql(format!(
            "UPDATE jobs SET status = $1, error = $2, lease_owner = NULL, \
               lease_expires_at = NULL, finished_at = CASE WHEN $3 THEN {now} END, \
               updated_at = {now} WHERE id = $4"
        )))
        .bind(<&str>::from(status))
        .bind(error)
        .bind(status.is_finished())
        .bind(id)
        .execute(&mut *tx)
        .await?;
        sqlx::query(sql(format!(
            "UPDATE claims SET ended_at = {now}, outcome = $1 WHERE job_id = $2 AND epoch = $3"
        )))
        .bind(<&str>::from(status))
        .bind(id)
        .bind(lease.epoch)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(true)
    }

    /// The fence every write under a lease passes first, inside the write's transaction:
    /// true when `lease` is the job's current claim and has not expired. It touches the job's
    /// row, so on PostgreSQL the row stays locked until the transaction ends and a claim of
    /// the job waits for it: no claim can slip between this check and the write it guards.
    async fn fence(
        &self,
        tx: &mut sqlx::Transaction<'static, sqlx::Any>,
        id: &str,
        lease: &Lease,
    ) -> Result<bool, StoreError> {
        let now = self.backend.now();
        let held = sqlx::query(sql(format!(
            "UPDATE jobs SET updated_at = {now} WHERE id = $1 AND lease_owner = $2 \
               AND lease_epoch = $3 AND status = 'running' AND lease_expires_at > {now}"
        )))
        .bind(id)
        .bind(&lease.owner)
        .bind(lease.epoch)
        .execute(&mut **tx)
        .await?;
        Ok(held.rows_affected() == 1)
    }

    /// As [`Store::fence`], refusing with [`StoreError::LeaseLost`].
    async fn require_lease(
        &self,
        tx: &mut sqlx::Transaction<'static, sqlx::Any>,
        id: &str,
        lease: &Lease,
    ) -> Result<(), StoreError> {
        if self.fence(tx, id, lease).await? {
            Ok(())
        } else {
            Err(StoreError::LeaseLost {
                job_id: id.to_string(),
                epoch: lease.epoch,
            })
        }
    }

    /// A job's claims, oldest first.
    pub async fn claims(&self, id: &str) -> Result<Vec<ClaimRow>, StoreError> {
        Ok(sqlx::query_as(sql(format!(
            "SELECT {} FROM claims WHERE job_id = $1 ORDER BY epoch",
            self.backend
                .columns("epoch, owner, claimed_at, ended_at, outcome")
        )))
        .bind(id)
        .fetch_all(&self.pool)
        .await?)
    }

    /// Cancels a queued job at once, or flags a running one. `None` when the job is finished
    /// or unknown.
    pub async fn request_cancel(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        let now = self.backend.now();
        let q = sql(format!(
            "UPDATE jobs SET \
               status = CASE WHEN status = 'queued' THEN 'cancelled' ELSE status END, \
               finished_at = CASE WHEN status = 'queued' THEN {now} ELSE finished_at END, \
               cancel_requested = 1, updated_at = {now} \
             WHERE id = $1 AND status IN ('queued', 'running') RETURNING {}",
            self.job_columns()
        ));
        Ok(sqlx::query_as(q)
            .bind(id)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// Re-queues a cancelled or failed training job. `None` when it is not one.
    pub async fn resume(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        let now = self.backend.now();
        let q = sql(format!(
            "UPDATE jobs SET status = 'queued', cancel_requested = 0, error = NULL, \
               finished_at = NULL, queued_at = {now}, updated_at = {now} \
             WHERE id = $1 AND kind = 'train' AND status IN ('cancelled', 'failed') \
             RETURNING {}",
            self.job_columns()
        ));
        Ok(sqlx::query_as(q)
            .bind(id)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// Deletes a finished job and its rows. False when it is not finished (or unknown).
    pub async fn delete_finished(&self, id: &str) -> Result<bool, StoreError> {
        let done = sqlx::query(
            "DELETE FROM jobs WHERE id = $1 AND status IN ('succeeded', 'failed', 'cancelled')",
        )
        .bind(id)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }
}

/// A SQLite URL that creates its file if missing, with the file's directory made.
fn sqlite_url(url: &str) -> Result<String, StoreError> {
    let path = url
        .trim_start_matches("sqlite://")
        .trim_start_matches("sqlite:");
    let path = path.split_once('?').map_or(path, |(path, _)| path);
    if let Some(parent) = Path::new(path).parent()
        && !parent.as_os_str().is_empty()
        && path != ":memory:"
    {
        std::fs::create_dir_all(parent).map_err(|e| StoreError::Database(sqlx::Error::Io(e)))?;
    }
    Ok(if url.contains('?') {
        url.to_string()
    } else {
        format!("{url}?mode=rwc")
    })
}

/// How long PostgreSQL lets a connection sit idle inside a transaction before it ends the
/// session. The store's transactions are a few statements issued back to back; one left
/// open is a process frozen (SIGSTOP, a paused VM) or cut off mid-write, and its row locks
/// would otherwise hold its job (the fence locks the job row) from every other worker until
/// it woke.
pub const IDLE_IN_TRANSACTION_TIMEOUT: Duration = Duration::from_secs(5);

/// Per-connection settings. SQLite: WAL (readers never block the writer), a writer waits
/// up to 5 s for the lock instead of failing, and foreign keys are enforced (SQLite's
/// default leaves them off). PostgreSQL: [`IDLE_IN_TRANSACTION_TIMEOUT`].
async fn prepare_connection(
    connection: &mut AnyConnection,
    backend: Backend,
) -> Result<(), sqlx::Error> {
    let settings = match backend {
        Backend::Sqlite => "PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL; \
                 PRAGMA busy_timeout = 5000; PRAGMA foreign_keys = ON;"
            .to_string(),
        Backend::Postgres => format!(
            "SET idle_in_transaction_session_timeout = {}",
            IDLE_IN_TRANSACTION_TIMEOUT.as_millis()
        ),
    };
    connection.execute(sql(settings)).await?;
    Ok(())
}

fn same_submission(existing: JobRow, request: &serde_json::Value) -> Inserted {
    let stored: Option<serde_json::Value> = serde_json::from_str(&existing.request).ok();
    if stored.as_ref() == Some(request) {
        Inserted::Existing(existing)
    } else {
        Inserted::Conflict(existing)
    }
}
