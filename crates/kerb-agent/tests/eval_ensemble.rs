//! Ensemble evaluation (`EvalRequest::ensemble`) through the real runner on saved checkpoints:
//! a checkpoint paired with itself plays exactly as alone, a second member changes what is
//! played, and a member that reads states otherwise is refused with a clear error; on
//! domain-randomised colours, the same seeds play other tracks, the same each time.

use kerb_agent::run::{CancelToken, EpisodeRecord, EpisodeRules, EvalRequest, Preset, RunEvent};
use kerb_agent::{AgentConfig, DdqnAgent};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The seed preset's network (small and fast to act with).
fn config() -> AgentConfig {
    Preset::Seed.hyperparameters().agent
}

/// Saves a fresh agent of `config` drawn from `seed` as `dir/name`.
fn checkpoint(dir: &Path, name: &str, config: &AgentConfig, seed: u64) -> PathBuf {
    let path = dir.join(name);
    let agent = DdqnAgent::new(config, seed).unwrap();
    agent.save(&path, &BTreeMap::new()).unwrap();
    path
}

/// Two short `standard` episodes of `checkpoint` with `ensemble`, their records without wall
/// times.
fn play(checkpoint: &Path, ensemble: &[PathBuf]) -> anyhow::Result<Vec<EpisodeRecord>> {
    play_colours(checkpoint, ensemble, false)
}

/// [`play`], on domain-randomised colours when `domain_randomize`.
fn play_colours(
    checkpoint: &Path,
    ensemble: &[PathBuf],
    domain_randomize: bool,
) -> anyhow::Result<Vec<EpisodeRecord>> {
    let request = EvalRequest {
        checkpoint: checkpoint.to_path_buf(),
        ensemble: ensemble.to_vec(),
        episodes: 2,
        seed: 1_000_000,
        rules: EpisodeRules::Standard,
        action_repeat: None,
        max_episode_steps: Some(60),
        record_gif: None,
        threads: 2,
        domain_randomize,
    };
    let mut records = Vec::new();
    let mut observer = |event: &RunEvent| {
        if let RunEvent::Episode(record) = event {
            records.push(EpisodeRecord {
                wall_time_s: 0.0,
                ..record.clone()
            });
        }
        Ok(())
    };
    kerb_agent::run::evaluate(&request, &mut observer, &CancelToken::new())?;
    Ok(records)
}

#[test]
fn an_ensemble_of_one_network_twice_plays_as_the_network_alone() {
    let dir = tempfile::tempdir().unwrap();
    let a = checkpoint(dir.path(), "a.safetensors", &config(), 1);
    let alone = play(&a, &[]).unwrap();
    assert_eq!(alone.len(), 2);
    assert_eq!(play(&a, std::slice::from_ref(&a)).unwrap(), alone);
}

#[test]
fn a_second_member_changes_the_values_played_on() {
    let dir = tempfile::tempdir().unwrap();
    let a = checkpoint(dir.path(), "a.safetensors", &config(), 1);
    let b = checkpoint(dir.path(), "b.safetensors", &config(), 2);
    let alone = play(&a, &[]).unwrap();
    let both = play(&a, std::slice::from_ref(&b)).unwrap();
    // The logged Q-value is the ensemble's mean at the action taken, not `a`'s own.
    let q = |records: &[EpisodeRecord]| records.iter().map(|r| r.q_values).collect::<Vec<_>>();
    assert_ne!(q(&both), q(&alone));
    assert_ne!(q(&both), q(&play(&b, &[]).unwrap()));
}

#[test]
fn a_member_reading_states_otherwise_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let a = checkpoint(dir.path(), "a.safetensors", &config(), 1);
    let mut stacked = config();
    stacked.frame_stack = 2;
    let other = checkpoint(dir.path(), "stacked.safetensors", &stacked, 1);
    let error = play(&a, &[other]).unwrap_err().to_string();
    assert!(
        error.contains("stacked.safetensors reads states otherwise"),
        "{error}"
    );
    let missing = dir.path().join("missing.safetensors");
    let error = format!("{:#}", play(&a, &[missing]).unwrap_err());
    assert!(error.contains("Failed to load"), "{error}");
}

#[test]
fn domain_randomised_colours_play_other_tracks() {
    let dir = tempfile::tempdir().unwrap();
    let a = checkpoint(dir.path(), "a.safetensors", &config(), 1);
    let plain = play_colours(&a, &[], false).unwrap();
    let randomised = play_colours(&a, &[], true).unwrap();
    assert_eq!(plain.len(), randomised.len());
    // The colours are drawn before each track, so the same seeds give other tracks.
    let tiles =
        |records: &[EpisodeRecord]| -> Vec<u64> { records.iter().map(|r| r.total_tiles).collect() };
    assert_ne!(tiles(&plain), tiles(&randomised));
    assert_eq!(
        randomised,
        play_colours(&a, &[], true).unwrap(),
        "and the same each time"
    );
}
