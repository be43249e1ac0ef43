//! A cancelled training run, resumed, equals one that was never interrupted (weights, optimiser,
//! ε, RNG and replay buffer all restored).

use kerb_agent::run::train::{TrainRequest, latest_checkpoint};
use kerb_agent::run::{CancelToken, EpisodeRecord, Preset, RunEvent, train};
use serde_json::json;
use std::path::Path;

fn request(dir: &Path, resume: bool) -> TrainRequest {
    let overrides = json!({"episodes": 5, "batch_size": 4, "learning_starts": 8});
    TrainRequest {
        hyperparameters: Preset::Seed
            .resolve(overrides.as_object().unwrap())
            .unwrap(),
        seed: 11,
        out_dir: dir.to_path_buf(),
        resume,
    }
}

/// Episode records without their wall time (the one field that is not reproducible).
fn comparable(records: Vec<EpisodeRecord>) -> Vec<EpisodeRecord> {
    records
        .into_iter()
        .map(|r| EpisodeRecord {
            wall_time_s: 0.0,
            ..r
        })
        .collect()
}

/// Runs training, cancelling once `cancel_after` episodes have been reported.
fn run(dir: &Path, resume: bool, cancel_after: Option<u64>) -> (Vec<EpisodeRecord>, bool) {
    let cancel = CancelToken::new();
    let mut episodes = Vec::new();
    let mut observer = |event: &RunEvent| -> anyhow::Result<()> {
        if let RunEvent::Episode(e) = event {
            episodes.push(e.clone());
            if cancel_after == Some(e.episode + 1) {
                cancel.cancel();
            }
        }
        Ok(())
    };
    let outcome = train(&request(dir, resume), &mut observer, &cancel).unwrap();
    (comparable(episodes), outcome.cancelled)
}

#[test]
fn a_cancelled_run_resumes_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let (first, cancelled) = run(&tmp.path().join("stitched"), false, Some(2));
    assert!(cancelled);
    assert_eq!(first.len(), 2);
    assert!(latest_checkpoint(&tmp.path().join("stitched")).exists());
    let (rest, cancelled) = run(&tmp.path().join("stitched"), true, None);
    assert!(!cancelled);
    let stitched: Vec<EpisodeRecord> = first.into_iter().chain(rest).collect();
    let (straight, _) = run(&tmp.path().join("straight"), false, None);
    assert_eq!(stitched.len(), 5);
    assert_eq!(stitched, straight);
}
