//! Housekeeping of abandoned epochs. Every run of a job writes its objects under its own
//! lease epoch (`jobs/<id>/e<epoch>/…`), and a job resumes only from the epoch that wrote its
//! latest checkpoint. So once the `latest` row points at epoch `L`, the objects of every
//! earlier epoch are garbage, except those a stored row still names (a `best` or `periodic`
//! checkpoint an earlier run wrote and no later one replaced): a run that lost its lease or
//! was killed left its replay-log segments and its unrecorded checkpoints there, and a
//! resumed run copied what it still needed into its own epoch before its first `latest` row.
//!
//! The rows are read first, in one statement, then the objects listed: an object an older
//! epoch adds after the read is one no row can come to name, since the store refuses every
//! write of an epoch that is not the job's current one, and the current epoch (at least `L`)
//! writes only its own keys. So nothing a row points at is ever deleted; what a stale run
//! writes after the listing waits for the next sweep, or the job's deletion.

use super::writer::PersistError;
use crate::artifacts::{Artifacts, Removed, abandoned_objects, epoch_of_key, job_prefix};
use crate::store::Store;

/// Deletes the objects of job `job_id`'s epochs before the one that wrote its `latest`
/// checkpoint that no row names; says how many objects and bytes went. A job with no
/// `latest` row keeps everything.
pub async fn remove_abandoned_epochs(
    store: &Store,
    artifacts: &Artifacts,
    job_id: &str,
) -> Result<Removed, PersistError> {
    let references = store.artifact_references(job_id).await?;
    let newest = references
        .latest
        .as_deref()
        .and_then(epoch_of_key)
        .filter(|(job, _)| job == job_id);
    let Some((_, newest)) = newest else {
        return Ok(Removed::default());
    };
    let objects = artifacts.list(&job_prefix(job_id)).await?;
    let doomed = abandoned_objects(&objects, job_id, newest, &references.keys);
    Ok(artifacts.remove_all(&doomed).await?)
}
