//! A run's files between its local working directory (`<data-dir>/jobs/<id>/`, where the RL
//! core reads and writes them) and the artifact store (where every machine finds them).
//!
//! Before a training run the working directory is made to hold exactly the job's latest
//! recorded boundary: its `latest` checkpoint and the replay-log segments that checkpoint
//! needs, fetched from the epoch that wrote it; a stale local copy from an earlier attempt on
//! this machine is discarded, since another machine may have gone further since. During the
//! run each checkpoint is uploaded before its row is recorded, and at every `latest` boundary
//! the replay log's new segments go up with it (segments pruned locally are deleted from this
//! epoch's keys). A resumed run uploads the segments it fetched into its own epoch, so every
//! epoch's keys hold all its `latest` checkpoint needs.

use crate::artifacts::{
    ArtifactError, Artifacts, Stored, checkpoint_key, epoch_of_key, eval_checkpoint_key,
    eval_member_key, replay_gif_key, segment_key,
};
use crate::scheduler::job_dir;
use crate::store::CheckpointRow;
use kerb_agent::run::eval::EvalRequest;
use kerb_agent::run::policy::{periodic_slot, slot_path};
use kerb_agent::run::train::{checkpoint_dir, latest_checkpoint, replay_log_dir};
use kerb_agent::run::{CheckpointKind, CheckpointRecord};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// One run's files: the job, the epoch it runs under, and what it has uploaded.
pub struct RunFiles {
    artifacts: Artifacts,
    job_id: String,
    epoch: i64,
    dir: PathBuf,
    /// Segment file names this run has uploaded under its epoch (one boundary at a time
    /// holds it).
    uploaded: tokio::sync::Mutex<BTreeSet<String>>,
}

impl RunFiles {
    /// The files of job `job_id`'s run under lease epoch `epoch`, working in `data_dir`.
    pub fn new(artifacts: Artifacts, data_dir: &Path, job_id: &str, epoch: i64) -> RunFiles {
        RunFiles {
            artifacts,
            job_id: job_id.to_string(),
            epoch,
            dir: job_dir(data_dir, job_id),
            uploaded: tokio::sync::Mutex::new(BTreeSet::new()),
        }
    }

    /// Makes the working directory hold the boundary `latest` records (nothing, for a job
    /// that never reached one), and the `periodic` checkpoints given (those a distillation at
    /// the run's end may teach from): the store's rows are the record, whatever the directory
    /// held.
    pub async fn restore_training(
        &self,
        latest: Option<&CheckpointRow>,
        periodic: &[CheckpointRow],
    ) -> Result<(), ArtifactError> {
        let checkpoints = checkpoint_dir(&self.dir);
        match tokio::fs::remove_dir_all(&checkpoints).await {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(source) => {
                return Err(ArtifactError::Local {
                    path: checkpoints,
                    source,
                });
            }
        }
        for row in periodic {
            let local = slot_path(&self.dir, &periodic_slot(row.episode as u64));
            self.artifacts.download(&row.path, &local).await?;
        }
        let Some(row) = latest else {
            return Ok(());
        };
        self.artifacts
            .download(&row.path, &latest_checkpoint(&self.dir))
            .await?;
        let Some((job, epoch)) = epoch_of_key(&row.path) else {
            return Ok(());
        };
        let log = replay_log_dir(&self.dir);
        let written = segment_key(&job, epoch, "");
        for segment in self.artifacts.list(&written).await? {
            let name = segment.key.rsplit('/').next().unwrap_or_default();
            // Segments of the episodes before the boundary; any later one was written after
            // it by a run that did not get to record its next boundary.
            if segment_episode(name).is_some_and(|n| n < row.episode as u64) {
                self.artifacts
                    .download(&segment.key, &log.join(name))
                    .await?;
            }
        }
        Ok(())
    }

    /// Fetches an evaluation job's checkpoint and its ensemble's further ones to the paths its
    /// run reads them from (`request`'s `checkpoint` and `ensemble`).
    pub async fn restore_evaluation(&self, request: &EvalRequest) -> Result<(), ArtifactError> {
        let id = &self.job_id;
        let primary = (eval_checkpoint_key(id), &request.checkpoint);
        let further =
            (request.ensemble.iter().enumerate()).map(|(i, p)| (eval_member_key(id, i), p));
        for (key, local) in std::iter::once(primary).chain(further) {
            self.artifacts.download(&key, local).await?;
        }
        Ok(())
    }

    /// Uploads a checkpoint the run just wrote, and at a `latest` boundary the replay log's
    /// new segments; returns where the checkpoint is, for its row.
    pub async fn publish_checkpoint(
        &self,
        record: &CheckpointRecord,
    ) -> Result<Stored, ArtifactError> {
        if record.kind == CheckpointKind::Latest {
            self.publish_replay_log().await?;
        }
        let slot: &str = record.kind.into();
        let key = checkpoint_key(&self.job_id, self.epoch, slot, record.episode);
        self.artifacts.upload(&record.path, &key).await
    }

    /// Uploads segments not yet uploaded by this run; deletes this run's uploads of segments
    /// the log has pruned since.
    async fn publish_replay_log(&self) -> Result<(), ArtifactError> {
        let log = replay_log_dir(&self.dir);
        let local = local_segments(&log).await?;
        let mut uploaded = self.uploaded.lock().await;
        let added: Vec<String> = local.difference(&uploaded).cloned().collect();
        for name in added {
            let key = segment_key(&self.job_id, self.epoch, &name);
            match self.artifacts.upload(&log.join(&name), &key).await {
                Ok(_) => {
                    uploaded.insert(name);
                }
                // The run goes on while its boundary is stored and prunes the log right after
                // its `latest` checkpoint: a segment gone since the listing is one that
                // checkpoint does not need.
                Err(ArtifactError::Local { source, .. })
                    if source.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(e),
            }
        }
        let pruned: Vec<String> = uploaded.difference(&local).cloned().collect();
        for name in pruned {
            let key = segment_key(&self.job_id, self.epoch, &name);
            self.artifacts.delete(&key).await?;
            uploaded.remove(&name);
        }
        Ok(())
    }

    /// Uploads a recorded evaluation's GIF.
    pub async fn publish_gif(&self, local: &Path) -> Result<(), ArtifactError> {
        self.artifacts
            .upload(local, &replay_gif_key(&self.job_id))
            .await
            .map(|_| ())
    }

    /// Deletes objects that rows no longer point at (a slot's earlier file), sparing the key
    /// just written.
    pub async fn discard(&self, replaced: &[String], kept: &str) -> Result<(), ArtifactError> {
        for key in replaced {
            if key != kept {
                self.artifacts.delete(key).await?;
            }
        }
        Ok(())
    }
}

/// The segment files in a replay-log directory (none when it does not exist).
async fn local_segments(log: &Path) -> Result<BTreeSet<String>, ArtifactError> {
    let mut names = BTreeSet::new();
    let mut entries = match tokio::fs::read_dir(log).await {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(names),
        Err(source) => {
            return Err(ArtifactError::Local {
                path: log.to_path_buf(),
                source,
            });
        }
    };
    while let Some(entry) = entries
        .next_entry()
        .await
        .map_err(|source| ArtifactError::Local {
            path: log.to_path_buf(),
            source,
        })?
    {
        let name = entry.file_name().to_string_lossy().into_owned();
        if segment_episode(&name).is_some() {
            names.insert(name);
        }
    }
    Ok(names)
}

/// The episode a segment file holds (`episode_<n>.seg`); `None` for any other file (a
/// temporary one being written, say).
fn segment_episode(name: &str) -> Option<u64> {
    name.strip_prefix("episode_")?
        .strip_suffix(".seg")?
        .parse()
        .ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_names() {
        assert_eq!(segment_episode("episode_00000012.seg"), Some(12));
        assert_eq!(segment_episode("episode_00000012.seg.tmp"), None);
        assert_eq!(segment_episode("latest.safetensors"), None);
    }
}
