//! Exact resume: a run stopped mid-episode (n-step window open) and resumed from its checkpoint
//! plus replay file trains on exactly what the uninterrupted run trains on.

use kerb_agent::run::Preset;
use kerb_agent::{AgentConfig, AgentError, DdqnAgent};
use kerb_env::rng::Pcg64;
use std::collections::BTreeMap;

fn config() -> AgentConfig {
    let mut c = Preset::Seed.hyperparameters().agent;
    c.buffer_size = 24;
    c.batch_size = 4;
    c.learning_starts = 4;
    c.n_step = 3;
    c
}

/// The world the agent acts in: pseudo-random frames and rewards, an episode end every 9 steps.
#[derive(Clone)]
struct World {
    rng: Pcg64,
    state: Vec<u8>,
    t: usize,
}

impl World {
    fn new(len: usize) -> Self {
        let mut rng = Pcg64::from_seed(3);
        let state = (0..len).map(|_| rng.below(256) as u8).collect();
        World { rng, state, t: 0 }
    }

    /// `decisions` runner-style steps (act, remember, learn, end_episode); the losses seen.
    fn drive(&mut self, agent: &mut DdqnAgent, decisions: usize) -> Vec<f32> {
        let mut losses = Vec::new();
        for _ in 0..decisions {
            let d = agent.act(&self.state).unwrap();
            let next: Vec<u8> = (0..self.state.len())
                .map(|_| self.rng.below(256) as u8)
                .collect();
            let reward = self.rng.uniform(-1.0, 1.0) as f32;
            let end = self.t % 9 == 8;
            agent
                .remember(&self.state, d.action, reward, &next, end, end)
                .unwrap();
            losses.extend(agent.learn().unwrap());
            if end {
                agent.end_episode((self.t / 9) as u64).unwrap();
            }
            self.state = next;
            self.t += 1;
        }
        losses
    }
}

#[test]
fn resume_from_checkpoint_and_replay_file_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let (ckpt, replay) = (
        dir.path().join("a.safetensors"),
        dir.path().join("a.replay"),
    );
    let mut whole = DdqnAgent::new(&config(), 5).unwrap();
    let len = whole.online().geometry().state_len();
    let mut world = World::new(len);
    // 31 steps: past an episode end and one step into a window of 3.
    world.drive(&mut whole, 31);
    whole.save(&ckpt, &BTreeMap::new()).unwrap();
    whole.save_replay(&replay).unwrap();
    let at_cut = world.clone();
    let tail = world.drive(&mut whole, 12);

    let (mut resumed, _) = DdqnAgent::load(&ckpt).unwrap();
    resumed.load_replay(&replay).unwrap();
    assert_eq!(at_cut.clone().drive(&mut resumed, 12), tail);
    assert_eq!(resumed.online().values(), whole.online().values());
    assert_eq!(resumed.target().values(), whole.target().values());
    assert_eq!(resumed.replay().len(), whole.replay().len());

    // Without the replay file the continuation differs (the test can tell them apart).
    let (mut empty, _) = DdqnAgent::load(&ckpt).unwrap();
    at_cut.clone().drive(&mut empty, 12);
    assert_ne!(empty.online().values(), whole.online().values());
}

#[test]
fn a_damaged_or_foreign_replay_file_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("r.replay");
    let mut agent = DdqnAgent::new(&config(), 1).unwrap();
    World::new(agent.online().geometry().state_len()).drive(&mut agent, 6);
    agent.save_replay(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    assert!(matches!(
        agent.load_replay(&path),
        Err(AgentError::ReplayFile { .. })
    ));
    assert_eq!(agent.replay().len(), 6 - 2);
    let mut other = config();
    other.buffer_size = 25;
    std::fs::write(&path, &bytes).unwrap();
    let mut foreign = DdqnAgent::new(&other, 1).unwrap();
    assert!(foreign.load_replay(&path).is_err());
    assert!(agent.load_replay(&dir.path().join("missing")).is_err());
}
