//! Where a job's files lie in a worker's data directory. The HTTP layer (a deleted job's
//! working directory) and [`crate::run_files`] (a run's local copy) find them here too, so
//! the layout is written once.

use std::path::{Path, PathBuf};

/// The directory holding a job's files.
pub fn job_dir(data_dir: &Path, job_id: &str) -> PathBuf {
    data_dir.join("jobs").join(job_id)
}

/// Where an eval job keeps its own copy of the checkpoint it evaluates.
pub fn eval_checkpoint_path(data_dir: &Path, job_id: &str) -> PathBuf {
    job_dir(data_dir, job_id).join("checkpoint.safetensors")
}

/// Where an eval job keeps its own copy of its ensemble's further checkpoint `index`.
pub fn eval_member_path(data_dir: &Path, job_id: &str, index: usize) -> PathBuf {
    job_dir(data_dir, job_id)
        .join("ensemble")
        .join(format!("{index}.safetensors"))
}

/// Where a recorded eval job keeps its first episode.
pub fn replay_path(data_dir: &Path, job_id: &str) -> PathBuf {
    job_dir(data_dir, job_id).join("replay.gif")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_file_of_a_job_lies_in_its_directory() {
        let data = Path::new("/data");
        let dir = job_dir(data, "j1");
        assert_eq!(dir, Path::new("/data/jobs/j1"));
        for file in [
            eval_checkpoint_path(data, "j1"),
            eval_member_path(data, "j1", 2),
            replay_path(data, "j1"),
        ] {
            assert!(file.starts_with(&dir), "{}", file.display());
        }
        assert_eq!(
            eval_member_path(data, "j1", 2),
            Path::new("/data/jobs/j1/ensemble/2.safetensors")
        );
    }
}
