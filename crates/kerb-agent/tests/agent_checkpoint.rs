//! The agent end to end: seeded determinism, and a checkpoint round trip that gives identical
//! Q-values and identical continued training.

use kerb_agent::run::Preset;
use kerb_agent::{AgentConfig, DdqnAgent};
use kerb_env::Pcg64;
use std::collections::BTreeMap;

/// A small, fast config: the seed preset's network with a short buffer and learning at once.
fn config() -> AgentConfig {
    let mut c = Preset::Seed.hyperparameters().agent;
    c.buffer_size = 64;
    c.batch_size = 4;
    c.learning_starts = 4;
    c.target_update_unit = kerb_agent::config::TargetUpdateUnit::Steps;
    c.target_update_interval = 3;
    c
}

/// Drives `agent` for `decisions` steps on pseudo-random states drawn from `world`, the way the
/// training runner does (act, remember, learn); returns the actions and losses seen.
fn drive(agent: &mut DdqnAgent, world: &mut Pcg64, decisions: usize) -> (Vec<usize>, Vec<f32>) {
    let len = agent.online().geometry().state_len();
    let mut state: Vec<u8> = (0..len).map(|_| world.below(256) as u8).collect();
    let (mut actions, mut losses) = (Vec::new(), Vec::new());
    for t in 0..decisions {
        let d = agent.act(&state).unwrap();
        let next: Vec<u8> = (0..len).map(|_| world.below(256) as u8).collect();
        let reward = world.uniform(-1.0, 1.0) as f32;
        let end = t % 7 == 6;
        agent
            .remember(&state, d.action, reward, &next, false, end)
            .unwrap();
        if let Some(loss) = agent.learn().unwrap() {
            losses.push(loss);
        }
        actions.push(d.action);
        state = next;
    }
    (actions, losses)
}

#[test]
fn same_seed_gives_same_weights_and_actions() {
    let mut a = DdqnAgent::new(&config(), 7).unwrap();
    let mut b = DdqnAgent::new(&config(), 7).unwrap();
    assert_eq!(a.online().values(), b.online().values());
    let run_a = drive(&mut a, &mut Pcg64::from_seed(1), 12);
    let run_b = drive(&mut b, &mut Pcg64::from_seed(1), 12);
    assert_eq!(run_a, run_b);
    assert!(!run_a.1.is_empty(), "no gradient step was taken");
    assert_eq!(a.online().values(), b.online().values());
    let c = DdqnAgent::new(&config(), 8).unwrap();
    assert_ne!(a.online().values(), c.online().values());
}

#[test]
fn checkpoint_round_trip_restores_everything() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("agent.safetensors");
    let mut agent = DdqnAgent::new(&config(), 3).unwrap();
    drive(&mut agent, &mut Pcg64::from_seed(2), 10);
    let mut extra = BTreeMap::new();
    extra.insert("episode".to_string(), "12".to_string());
    extra.insert("global_step".to_string(), "345".to_string());
    agent.save(&path, &extra).unwrap();

    let (restored, extra_back) = DdqnAgent::load(&path).unwrap();
    assert_eq!(extra_back, extra);
    assert_eq!(restored.config(), agent.config());
    assert_eq!(restored.online().values(), agent.online().values());
    assert_eq!(restored.target().values(), agent.target().values());
    assert_eq!(restored.adam(), agent.adam());
    assert_eq!(restored.progress(), agent.progress());
    assert_eq!(restored.rng(), agent.rng());
    let probe = vec![77u8; agent.online().geometry().state_len()];
    assert_eq!(
        restored.q_values(&probe).unwrap(),
        agent.q_values(&probe).unwrap()
    );
}

#[test]
fn restored_agent_continues_training_identically() {
    let mut polyak = config();
    polyak.target_update_tau = 0.3;
    polyak.target_update_interval = 1;
    for config in [config(), polyak] {
        continues_identically_after_a_round_trip(&config);
    }
}

/// Trains, saves, loads, and checks the loaded agent trains on exactly as the original does;
/// under a Polyak target the target differs from the online weights at every save.
fn continues_identically_after_a_round_trip(config: &AgentConfig) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("agent.safetensors");
    let mut original = DdqnAgent::new(config, 5).unwrap();
    let mut world = Pcg64::from_seed(4);
    drive(&mut original, &mut world, 9);
    assert_ne!(original.target().values(), original.online().values());
    original.save(&path, &BTreeMap::new()).unwrap();
    let (mut restored, _) = DdqnAgent::load(&path).unwrap();
    // The replay buffer is not part of the checkpoint: both continue from an empty one.
    let mut fresh_replay = original.clone();
    fresh_replay.clear_replay();
    let mut world_b = world;
    let a = drive(&mut fresh_replay, &mut world, 10);
    let b = drive(&mut restored, &mut world_b, 10);
    assert_eq!(a, b);
    assert!(!a.1.is_empty());
    assert_eq!(fresh_replay.online().values(), restored.online().values());
    assert_eq!(fresh_replay.target().values(), restored.target().values());
    assert_eq!(fresh_replay.epsilon(), restored.epsilon());
    assert_eq!(fresh_replay.gradient_steps(), restored.gradient_steps());
}
