//! What the artifact store's housekeeping must leave alone: the keys a job's rows name.

use super::{Store, StoreError};
use kerb_agent::run::CheckpointKind;
use std::collections::BTreeSet;

/// The artifact keys a job's rows point at, read in one statement (one snapshot).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ArtifactReferences {
    /// The key of the job's `latest` checkpoint.
    pub latest: Option<String>,
    /// Every key the job's checkpoint rows name, `latest` among them.
    pub keys: BTreeSet<String>,
}

impl Store {
    /// The artifact keys job `job_id`'s checkpoint rows name: the only rows that name
    /// objects (an evaluation job's files are its own copies, at keys outside any epoch).
    pub async fn artifact_references(
        &self,
        job_id: &str,
    ) -> Result<ArtifactReferences, StoreError> {
        let rows: Vec<(String, String)> =
            sqlx::query_as("SELECT kind, path FROM checkpoints WHERE job_id = $1")
                .bind(job_id)
                .fetch_all(&self.pool)
                .await?;
        let latest_kind: &str = CheckpointKind::Latest.into();
        let latest = rows
            .iter()
            .find(|(kind, _)| kind == latest_kind)
            .map(|(_, path)| path.clone());
        Ok(ArtifactReferences {
            latest,
            keys: rows.into_iter().map(|(_, path)| path).collect(),
        })
    }
}
