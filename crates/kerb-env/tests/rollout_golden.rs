//! Fixed rollouts of the env, written to `tests/data/rollouts.json` so that other front ends
//! (the Python package's tests, `python/tests/`) can check that they give the Rust env's
//! observations, rewards and flags bit for bit. This test fails when the file is no longer
//! what the crate produces; regenerate it with
//!
//! ```text
//! KERB_UPDATE_GOLDEN=1 cargo test --release -p kerb-env --test rollout_golden
//! ```

mod render_common;

use kerb_env::{Action, CarRacing, Controls, EnvOptions, LapRule};
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

/// One scripted episode: options, seed and actions.
struct Case {
    name: &'static str,
    seed: u64,
    lap_rule: LapRule,
    lap_complete_percent: f64,
    actions: Vec<Action>,
}

/// Continuous controls from values that float32 holds exactly, so the Python side's
/// `Box(float32)` actions are the same numbers.
fn continuous(steer: f64, gas: f64, brake: f64) -> Action {
    Action::Continuous(Controls { steer, gas, brake })
}

/// Gas for a second, then a weave with braking taps: tiles, curbs, grass and the lap counter.
fn weave(steps: usize) -> Vec<Action> {
    (0..steps)
        .map(|t| match t {
            0..60 => continuous(0.0, 1.0, 0.0),
            _ => {
                let steer = ((t / 20) % 3) as f64 * 0.5 - 0.5;
                let gas = if t % 4 < 3 { 0.5 } else { 0.0 };
                let brake = if t % 50 == 49 { 0.25 } else { 0.0 };
                continuous(steer, gas, brake)
            }
        })
        .collect()
}

/// Gymnasium's discrete table in a repeating pattern.
fn discrete_pattern(steps: usize) -> Vec<Action> {
    const PATTERN: [usize; 8] = [3, 3, 3, 1, 3, 2, 0, 4];
    (0..steps)
        .map(|t| Action::GymDiscrete(PATTERN[t % PATTERN.len()]))
        .collect()
}

fn cases() -> Vec<Case> {
    vec![
        Case {
            name: "weave-seed0",
            seed: 0,
            lap_rule: LapRule::Reference,
            lap_complete_percent: 0.95,
            actions: weave(300),
        },
        Case {
            name: "discrete-seed7",
            seed: 7,
            lap_rule: LapRule::Reference,
            lap_complete_percent: 0.95,
            actions: discrete_pattern(250),
        },
        Case {
            // Gas for a second, then coasting straight on: off the road and out of the
            // playfield (−100), under the fixed lap rule.
            name: "off-playfield-seed0-fixed",
            seed: 0,
            lap_rule: LapRule::Fixed,
            lap_complete_percent: 0.5,
            actions: (0..1500)
                .map(|t| continuous(0.0, if t < 60 { 1.0 } else { 0.0 }, 0.0))
                .collect(),
        },
    ]
}

fn sha256(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn action_json(action: &Action) -> Value {
    match *action {
        Action::Continuous(c) => json!([c.steer, c.gas, c.brake]),
        Action::GymDiscrete(i) | Action::Paper(i) => json!(i),
    }
}

/// Runs a case until it terminates or its actions run out, then resets without a seed (the
/// next track of the stream).
fn run(case: &Case) -> Value {
    let mut env = CarRacing::new(EnvOptions {
        max_episode_steps: None,
        lap_rule: case.lap_rule,
        lap_complete_percent: case.lap_complete_percent,
        ..EnvOptions::default()
    });
    let reset = sha256(env.reset(case.seed));
    let mut steps = Vec::new();
    for action in &case.actions {
        let step = env.step(*action).expect("scripted actions are valid");
        steps.push(json!({
            "obs_sha256": sha256(step.observation),
            "reward": step.reward,
            "terminated": step.terminated,
            "truncated": step.truncated,
            "tiles_visited": step.info.tiles_visited,
            "speed": step.info.speed,
            "on_grass": step.info.on_grass,
            "lap_finished": step.info.lap_finished,
        }));
        if step.terminated {
            break;
        }
    }
    let continued = sha256(env.reset_continue());
    json!({
        "name": case.name,
        "seed": case.seed,
        "continuous": matches!(case.actions[0], Action::Continuous(_)),
        "lap_rule": case.lap_rule,
        "lap_complete_percent": case.lap_complete_percent,
        "actions": case.actions[..steps.len()].iter().map(action_json).collect::<Vec<_>>(),
        "reset_obs_sha256": reset,
        "steps": steps,
        "next_reset_obs_sha256": continued,
    })
}

fn golden() -> Value {
    json!({
        "about": "kerb-env rollouts (tests/rollout_golden.rs); regenerate with \
                  KERB_UPDATE_GOLDEN=1 cargo test --release -p kerb-env --test rollout_golden",
        "cases": cases().iter().map(run).collect::<Vec<_>>(),
    })
}

#[test]
fn rollouts_file_is_what_the_crate_produces() {
    let path = render_common::reference_dir().join("rollouts.json");
    // Compared as text: JSON floats are written shortest-round-trip, so equal text is equal
    // numbers, and no parser's rounding is involved.
    let produced = serde_json::to_string(&golden()).unwrap() + "\n";
    if std::env::var_os("KERB_UPDATE_GOLDEN").is_some() {
        std::fs::write(&path, &produced).unwrap();
    }
    let stored = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (see this file's header)", path.display()));
    assert!(
        stored == produced,
        "{} is stale: regenerate it (see this file's header)",
        path.display()
    );
}

#[test]
fn the_off_playfield_case_ends_with_the_penalty() {
    let case = &golden()["cases"][2];
    let last = case["steps"].as_array().unwrap().last().unwrap();
    assert_eq!(last["terminated"], true);
    assert_eq!(last["reward"], -100.0);
    assert_eq!(last["lap_finished"], false);
}
