//! A cancelled training run, resumed, equals one that was never interrupted: the same episodes
//! row for row and the same final checkpoint (weights, optimiser, ε, RNG), whether the cancel
//! lands at an episode boundary, inside an episode, or inside an evaluation.

use kerb_agent::checkpoint::contents;
use kerb_agent::run::train::{TrainRequest, latest_checkpoint};
use kerb_agent::run::{CancelToken, EpisodeRecord, Preset, RunEvent, train};
use serde_json::json;
use std::path::Path;
use std::time::Duration;

const EPISODES: u64 = 6;

fn request(dir: &Path, resume: bool) -> TrainRequest {
    // An evaluation every other episode, so some cancels land inside one.
    let overrides = json!({
        "episodes": EPISODES, "batch_size": 4, "learning_starts": 8,
        "eval_interval": 2, "eval_episodes": 1, "eval_rules": "seed-test"
    });
    let mut hyperparameters = Preset::Seed
        .resolve(overrides.as_object().unwrap())
        .unwrap();
    // A buffer smaller than the run (below what a submission may ask for, which only code
    // can set), so the rebuilt buffer has evicted and wrapped.
    hyperparameters.agent.buffer_size = 150;
    TrainRequest {
        hyperparameters,
        seed: 11,
        out_dir: dir.to_path_buf(),
        resume,
        threads: 1,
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

/// When to cancel a run.
#[derive(Clone, Copy, Debug)]
enum Stop {
    Never,
    /// Right as episode `n` (0-based) is reported, before its boundary is saved.
    AtEpisode(u64),
    /// `fraction` of episode `n`'s own wall time after it is reported: somewhere inside the
    /// next episode (or the evaluation after `n`).
    After(u64, f64),
}

/// Runs training with `stop`; the episodes reported and whether it was cancelled.
fn run(dir: &Path, resume: bool, stop: Stop) -> (Vec<EpisodeRecord>, bool) {
    let cancel = CancelToken::new();
    let mut episodes = Vec::new();
    let mut observer = |event: &RunEvent| -> anyhow::Result<()> {
        if let RunEvent::Episode(e) = event {
            episodes.push(e.clone());
            match stop {
                Stop::AtEpisode(n) if n == e.episode => cancel.cancel(),
                Stop::After(n, fraction) if n == e.episode => {
                    let delay = Duration::from_secs_f64(e.wall_time_s * fraction);
                    let cancel = cancel.clone();
                    std::thread::spawn(move || {
                        std::thread::sleep(delay);
                        cancel.cancel();
                    });
                }
                _ => {}
            }
        }
        Ok(())
    };
    let outcome = train(&request(dir, resume), &mut observer, &cancel).unwrap();
    (comparable(episodes), outcome.cancelled)
}

/// Stops a run once by `stop`, resumes it to the end, and compares it with `straight`.
fn stop_and_resume(dir: &Path, stop: Stop, straight: &[EpisodeRecord], straight_dir: &Path) {
    let (first, cancelled) = run(dir, false, stop);
    assert!(cancelled, "{stop:?}");
    let (rest, cancelled) = run(dir, true, Stop::Never);
    assert!(!cancelled);
    // Episodes reported after the last saved boundary are played again; the replay wins.
    let resumed_from = rest.first().map_or(EPISODES, |r| r.episode);
    let mut stitched: Vec<EpisodeRecord> = first
        .into_iter()
        .filter(|r| r.episode < resumed_from)
        .collect();
    stitched.extend(rest);
    assert_eq!(stitched, straight, "{stop:?}");
    assert_eq!(
        contents(&latest_checkpoint(dir)).unwrap(),
        contents(&latest_checkpoint(straight_dir)).unwrap(),
        "{stop:?}: the final checkpoints differ"
    );
}

#[test]
fn a_run_cancelled_anywhere_resumes_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let straight_dir = tmp.path().join("straight");
    let (straight, _) = run(&straight_dir, false, Stop::Never);
    assert_eq!(straight.len() as u64, EPISODES);
    let stops = [
        Stop::AtEpisode(1),
        Stop::After(0, 0.1),
        Stop::After(1, 0.5),
        Stop::After(2, 0.3),
        Stop::After(3, 0.9),
    ];
    for (i, stop) in stops.into_iter().enumerate() {
        stop_and_resume(
            &tmp.path().join(format!("stop{i}")),
            stop,
            &straight,
            &straight_dir,
        );
    }
}

#[test]
fn a_finished_run_can_be_extended_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("extended");
    let mut short = request(&dir, false);
    short.hyperparameters.run.episodes = 4;
    let mut reported = Vec::new();
    let mut observer = |event: &RunEvent| -> anyhow::Result<()> {
        if let RunEvent::Episode(e) = event {
            reported.push(e.clone());
        }
        Ok(())
    };
    train(&short, &mut observer, &CancelToken::new()).unwrap();
    train(&request(&dir, true), &mut observer, &CancelToken::new()).unwrap();
    let straight_dir = tmp.path().join("straight");
    let (straight, _) = run(&straight_dir, false, Stop::Never);
    assert_eq!(comparable(reported), straight);
    assert_eq!(
        contents(&latest_checkpoint(&dir)).unwrap(),
        contents(&latest_checkpoint(&straight_dir)).unwrap()
    );
}

/// Episode and evaluation records of a run at `threads`, the batch split in two shards.
fn sharded_run(dir: &Path, threads: usize) -> (Vec<EpisodeRecord>, Vec<String>) {
    let mut sharded = request(dir, false);
    sharded.hyperparameters.agent.update_shards = 2;
    sharded.hyperparameters.run.eval_episodes = 3;
    sharded.threads = threads;
    let (mut episodes, mut evaluations) = (Vec::new(), Vec::new());
    let mut observer = |event: &RunEvent| -> anyhow::Result<()> {
        match event {
            RunEvent::Episode(e) => episodes.push(e.clone()),
            RunEvent::Evaluation(e) => evaluations.push(format!("{e:?}")),
            _ => {}
        }
        Ok(())
    };
    train(&sharded, &mut observer, &CancelToken::new()).unwrap();
    (comparable(episodes), evaluations)
}

#[test]
fn the_thread_count_changes_nothing_but_the_wall_time() {
    let tmp = tempfile::tempdir().unwrap();
    let (one, two) = (tmp.path().join("one"), tmp.path().join("two"));
    let (episodes_one, evaluations_one) = sharded_run(&one, 1);
    let (episodes_two, evaluations_two) = sharded_run(&two, 2);
    assert_eq!(episodes_one.len() as u64, EPISODES);
    assert_eq!(evaluations_one.len() as u64, EPISODES / 2);
    assert_eq!(episodes_one, episodes_two);
    assert_eq!(evaluations_one, evaluations_two);
    assert_eq!(
        contents(&latest_checkpoint(&one)).unwrap(),
        contents(&latest_checkpoint(&two)).unwrap()
    );
}
