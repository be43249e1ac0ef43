//! What a run leaves behind: episodes, checkpoints and evaluations. Writes are made under the
//! job's [`Lease`] and refused once it is lost; reads are free.

use super::rows::EpisodeRow;
use super::sql;
use super::{CheckpointRow, EvaluationRow, Lease, RecentPace, Store, StoreError, Totals};
use crate::artifacts::Stored;
use crate::jobs::{CheckpointSlot, CheckpointWhich, JobStatus};
use kerb_agent::run::events::EvaluationRecord;
use kerb_agent::run::{CheckpointKind, CheckpointRecord, EpisodeRecord};

/// The columns of [`CheckpointRow`], as [`super::Backend::columns`] reads them.
const CHECKPOINT_COLUMNS: &str =
    "id, job_id, kind, episode, global_step, path, size_bytes, eval_mean_return, created_at";

const EPISODE_COLUMNS: &str = "episode, seed, steps, decisions, episodic_return, \
    clipped_return, tiles_visited, total_tiles, exploration_rate, td_loss, q_values, \
    global_step, wall_time_s, end_reason";

impl Store {
    /// Stores an episode exactly once (a re-report replaces it) and updates the job's progress.
    pub async fn upsert_episode(
        &self,
        job_id: &str,
        lease: &Lease,
        e: &EpisodeRecord,
    ) -> Result<(), StoreError> {
        let now = self.backend.now();
        let mut tx = self.begin_write().await?;
        self.require_lease(&mut tx, job_id, lease).await?;
        sqlx::query(sql(format!(
            "INSERT INTO episodes (job_id, episode, seed, steps, decisions, episodic_return, \
               clipped_return, tiles_visited, total_tiles, exploration_rate, td_loss, q_values, \
               global_step, wall_time_s, end_reason, created_at, updated_at, lease_epoch) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, {now}, \
                     {now}, $16) \
             ON CONFLICT (job_id, episode) DO UPDATE SET seed = excluded.seed, \
               steps = excluded.steps, decisions = excluded.decisions, \
               episodic_return = excluded.episodic_return, \
               clipped_return = excluded.clipped_return, tiles_visited = excluded.tiles_visited, \
               total_tiles = excluded.total_tiles, exploration_rate = excluded.exploration_rate, \
               td_loss = excluded.td_loss, q_values = excluded.q_values, \
               global_step = excluded.global_step, wall_time_s = excluded.wall_time_s, \
               end_reason = excluded.end_reason, updated_at = excluded.updated_at, \
               lease_epoch = excluded.lease_epoch"
        )))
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
        .bind(lease.epoch)
        .execute(&mut *tx)
        .await?;
        sqlx::query(sql(format!(
            "UPDATE jobs SET \
               episodes_done = (SELECT COUNT(*) FROM episodes WHERE job_id = $1), \
               global_step = $2, latest_return = $3, \
               best_return = (SELECT MAX(episodic_return) FROM episodes WHERE job_id = $1), \
               updated_at = {now} \
             WHERE id = $1"
        )))
        .bind(job_id)
        .bind(e.global_step as i64)
        .bind(e.episodic_return)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(())
    }

    /// Records a checkpoint stored at `stored` (an artifact key). A job has one `latest` and
    /// one `best` checkpoint, so their older rows go; periodic ones accumulate. Returns the
    /// row and where the rows it replaced pointed, whose objects nothing names any more.
    pub async fn record_checkpoint(
        &self,
        job_id: &str,
        lease: &Lease,
        c: &CheckpointRecord,
        stored: &Stored,
    ) -> Result<(CheckpointRow, Vec<String>), StoreError> {
        let now = self.backend.now();
        let kind = <&str>::from(c.kind);
        let id = uuid::Uuid::new_v4().to_string();
        let mut tx = self.begin_write().await?;
        self.require_lease(&mut tx, job_id, lease).await?;
        let mut replaced = Vec::new();
        if c.kind != CheckpointKind::Periodic {
            replaced = sqlx::query_scalar(
                "DELETE FROM checkpoints WHERE job_id = $1 AND kind = $2 RETURNING path",
            )
            .bind(job_id)
            .bind(kind)
            .fetch_all(&mut *tx)
            .await?;
        }
        let q = sql(format!(
            "INSERT INTO checkpoints (id, job_id, kind, episode, global_step, path, size_bytes, \
               eval_mean_return, created_at, updated_at, lease_epoch) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, {now}, {now}, $9) \
             ON CONFLICT (job_id, kind, episode) DO UPDATE SET global_step = excluded.global_step, \
               path = excluded.path, size_bytes = excluded.size_bytes, \
               eval_mean_return = excluded.eval_mean_return, updated_at = excluded.updated_at, \
               lease_epoch = excluded.lease_epoch \
             RETURNING {}",
            self.backend.columns(CHECKPOINT_COLUMNS)
        ));
        let row = sqlx::query_as(q)
            .bind(&id)
            .bind(job_id)
            .bind(kind)
            .bind(c.episode as i64)
            .bind(c.global_step as i64)
            .bind(&stored.key)
            .bind(stored.size as i64)
            .bind(c.eval_mean_return)
            .bind(lease.epoch)
            .fetch_one(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok((row, replaced))
    }

    /// Stores an evaluation summary once per (job, episode, rules).
    pub async fn upsert_evaluation(
        &self,
        job_id: &str,
        lease: &Lease,
        e: &EvaluationRecord,
    ) -> Result<(), StoreError> {
        let now = self.backend.now();
        let s = &e.summary;
        let mut tx = self.begin_write().await?;
        self.require_lease(&mut tx, job_id, lease).await?;
        sqlx::query(sql(format!(
            "INSERT INTO evaluations (job_id, episode, rules, count, max_return, min_return, \
               mean_return, std_return, variance_return, created_at, updated_at, lease_epoch) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, {now}, {now}, $10) \
             ON CONFLICT (job_id, episode, rules) DO UPDATE SET count = excluded.count, \
               max_return = excluded.max_return, min_return = excluded.min_return, \
               mean_return = excluded.mean_return, std_return = excluded.std_return, \
               variance_return = excluded.variance_return, updated_at = excluded.updated_at, \
               lease_epoch = excluded.lease_epoch"
        )))
        .bind(job_id)
        .bind(e.episode as i64)
        .bind(<&str>::from(e.rules))
        .bind(s.count as i64)
        .bind(s.max)
        .bind(s.min)
        .bind(s.mean)
        .bind(s.std)
        .bind(s.variance)
        .bind(lease.epoch)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(())
    }

    // ----- reads ------------------------------------------------------------------------

    /// A job's episodes in order.
    pub async fn episodes(&self, job_id: &str) -> Result<Vec<EpisodeRecord>, StoreError> {
        self.episodes_from(job_id, 0).await
    }

    /// A job's episodes numbered `first` and later, in order.
    pub async fn episodes_from(
        &self,
        job_id: &str,
        first: u64,
    ) -> Result<Vec<EpisodeRecord>, StoreError> {
        let q = sql(format!(
            "SELECT {EPISODE_COLUMNS} FROM episodes WHERE job_id = $1 AND episode >= $2 \
             ORDER BY episode"
        ));
        let rows: Vec<EpisodeRow> = sqlx::query_as(q)
            .bind(job_id)
            .bind(i64::try_from(first).unwrap_or(i64::MAX))
            .fetch_all(&self.pool)
            .await?;
        Ok(rows.into_iter().map(EpisodeRecord::from).collect())
    }

    /// Frames, seconds and count of a job's last `window` episodes.
    pub async fn recent_pace(&self, job_id: &str, window: i64) -> Result<RecentPace, StoreError> {
        // The casts keep both backends on doubles: PostgreSQL sums integers as NUMERIC.
        let (steps, seconds, episodes): (Option<f64>, Option<f64>, i64) = sqlx::query_as(
            "SELECT CAST(SUM(steps) AS DOUBLE PRECISION), SUM(wall_time_s), COUNT(*) FROM \
               (SELECT steps, wall_time_s FROM episodes WHERE job_id = $1 \
                ORDER BY episode DESC LIMIT $2) AS recent",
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
        let columns = self.backend.columns(CHECKPOINT_COLUMNS);
        let q = sql(format!(
            "SELECT {columns} FROM checkpoints WHERE job_id = $1 \
             ORDER BY episode, kind"
        ));
        Ok(sqlx::query_as(q).bind(job_id).fetch_all(&self.pool).await?)
    }

    /// One checkpoint.
    pub async fn checkpoint(&self, id: &str) -> Result<Option<CheckpointRow>, StoreError> {
        let columns = self.backend.columns(CHECKPOINT_COLUMNS);
        let q = sql(format!("SELECT {columns} FROM checkpoints WHERE id = $1"));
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
            CheckpointWhich::Slot(CheckpointSlot::Distilled) => (Some("distilled"), None),
            CheckpointWhich::Episode(n) => (None, Some(*n as i64)),
        };
        let columns = self.backend.columns(CHECKPOINT_COLUMNS);
        // An episode names what training wrote after it, never the student taught later.
        let q = sql(format!(
            "SELECT {columns} FROM checkpoints WHERE job_id = $1 \
               AND ($2 IS NULL OR kind = $2) \
               AND ($3 IS NULL OR (episode = $3 AND kind <> 'distilled')) \
             ORDER BY episode DESC, kind LIMIT 1"
        ));
        Ok(sqlx::query_as(q)
            .bind(job_id)
            .bind(kind)
            .bind(episode)
            .fetch_optional(&self.pool)
            .await?)
    }

    /// A job's evaluations, in training order.
    pub async fn evaluations(&self, job_id: &str) -> Result<Vec<EvaluationRow>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT episode, rules, count, max_return, min_return, mean_return, std_return, \
               variance_return FROM evaluations WHERE job_id = $1 ORDER BY episode, rules",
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
                let parsed = status.parse::<JobStatus>();
                parsed
                    .map(|s| (s, n))
                    .map_err(|_| StoreError::Corrupt(format!("a job's status is `{status}`")))
            })
            .collect::<Result<_, _>>()?;
        let (episodes, env_steps): (i64, Option<i64>) = sqlx::query_as(
            "SELECT (SELECT COUNT(*) FROM episodes), CAST(SUM(global_step) AS BIGINT) FROM jobs",
        )
        .fetch_one(&self.pool)
        .await?;
        Ok(Totals {
            jobs_by_status,
            episodes,
            env_steps: env_steps.unwrap_or(0),
        })
    }
}
