//! The `experiments` table: an experiment's spec and its cancel flag. Its jobs are ordinary
//! jobs, found by their submission ids or their `experiment_id`.

use super::rows::ExperimentRow;
use super::{Store, StoreError, sql};

/// The columns of [`ExperimentRow`], as [`super::Backend::columns`] reads them.
const EXPERIMENT_COLUMNS: &str = "id, name, spec, cancel_requested, created_at, updated_at";

impl Store {
    /// Stores a new experiment's spec (JSON).
    pub async fn insert_experiment(
        &self,
        id: &str,
        name: &str,
        spec: &str,
    ) -> Result<ExperimentRow, StoreError> {
        let now = self.backend.now();
        sqlx::query(sql(format!(
            "INSERT INTO experiments (id, name, spec, created_at, updated_at) \
             VALUES ($1, $2, $3, {now}, {now})"
        )))
        .bind(id)
        .bind(name)
        .bind(spec)
        .execute(&self.pool)
        .await?;
        self.experiment(id)
            .await?
            .ok_or_else(|| StoreError::Corrupt(format!("experiment {id} vanished after insert")))
    }

    /// One experiment.
    pub async fn experiment(&self, id: &str) -> Result<Option<ExperimentRow>, StoreError> {
        Ok(sqlx::query_as(sql(format!(
            "SELECT {} FROM experiments WHERE id = $1",
            self.backend.columns(EXPERIMENT_COLUMNS)
        )))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?)
    }

    /// Every experiment, newest first.
    pub async fn experiments(&self) -> Result<Vec<ExperimentRow>, StoreError> {
        Ok(sqlx::query_as(sql(format!(
            "SELECT {} FROM experiments ORDER BY created_at DESC, id",
            self.backend.columns(EXPERIMENT_COLUMNS)
        )))
        .fetch_all(&self.pool)
        .await?)
    }

    /// Flags an experiment cancelled; `None` when there is no such experiment.
    pub async fn request_experiment_cancel(
        &self,
        id: &str,
    ) -> Result<Option<ExperimentRow>, StoreError> {
        self.set_experiment_cancel(id, true).await
    }

    /// Clears an experiment's cancel flag, so that it makes jobs again; `None` when there is
    /// no such experiment.
    pub async fn clear_experiment_cancel(
        &self,
        id: &str,
    ) -> Result<Option<ExperimentRow>, StoreError> {
        self.set_experiment_cancel(id, false).await
    }

    async fn set_experiment_cancel(
        &self,
        id: &str,
        cancel: bool,
    ) -> Result<Option<ExperimentRow>, StoreError> {
        sqlx::query(sql(format!(
            "UPDATE experiments SET cancel_requested = $1, updated_at = {} WHERE id = $2",
            self.backend.now()
        )))
        .bind(i64::from(cancel))
        .bind(id)
        .execute(&self.pool)
        .await?;
        self.experiment(id).await
    }

    /// Deletes an experiment's row (its jobs are deleted one by one before); false when there
    /// was none.
    pub async fn delete_experiment(&self, id: &str) -> Result<bool, StoreError> {
        let done = sqlx::query("DELETE FROM experiments WHERE id = $1")
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected() == 1)
    }

    /// The job a submission id names, if it was submitted.
    pub async fn job_by_submission_id(
        &self,
        submission_id: &str,
    ) -> Result<Option<super::JobRow>, StoreError> {
        self.job_by_submission(Some(submission_id)).await
    }

    /// Every job an experiment made, in submission order.
    pub async fn experiment_jobs(
        &self,
        experiment_id: &str,
    ) -> Result<Vec<super::JobRow>, StoreError> {
        let q = sql(format!(
            "SELECT {} FROM jobs WHERE experiment_id = $1 ORDER BY seq",
            self.job_columns()
        ));
        Ok(sqlx::query_as(q)
            .bind(experiment_id)
            .fetch_all(&self.pool)
            .await?)
    }
}
