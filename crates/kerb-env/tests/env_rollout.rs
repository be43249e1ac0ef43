//! The car against the reference's own rollout (spec §11) and the episode contract (§5, §6):
//! first-step payment, coasting, leaving the playfield, determinism, bad actions.

use kerb_env::{Action, CarRacing, Controls, EnvError, EnvOptions, LapRule};

fn physics_only() -> EnvOptions {
    EnvOptions {
        render_observation: false,
        ..EnvOptions::default()
    }
}

fn continuous(steer: f64, gas: f64, brake: f64) -> Action {
    Action::Continuous(Controls { steer, gas, brake })
}

/// One row of the reference rollout: after `step` agent steps, speed, tiles and return.
struct Anchor {
    step: u32,
    speed: f64,
    tiles: usize,
    episode_return: f64,
}

/// reset(0); [0, 1, 0] for 60 steps then [0, 0, 0] (Gymnasium 1.4.0 + pybox2d 2.3.10).
const REFERENCE: [Anchor; 5] = [
    Anchor {
        step: 1,
        speed: 2.1912,
        tiles: 2,
        episode_return: 6.1696,
    },
    Anchor {
        step: 10,
        speed: 10.5135,
        tiles: 2,
        episode_return: 5.2696,
    },
    Anchor {
        step: 50,
        speed: 45.5324,
        tiles: 9,
        episode_return: 23.2132,
    },
    Anchor {
        step: 100,
        speed: 61.9531,
        tiles: 20,
        episode_return: 52.6959,
    },
    Anchor {
        step: 200,
        speed: 61.9531,
        tiles: 20,
        episode_return: 42.6959,
    },
];

/// Runs the reference rollout and returns (speed, tiles, return) at every anchor step.
fn rollout(options: EnvOptions) -> Vec<(f64, usize, f64)> {
    let mut env = CarRacing::new(options);
    env.reset(0);
    let mut out = Vec::new();
    for step in 1..=200 {
        let gas = if step <= 60 { 1.0 } else { 0.0 };
        let s = env.step(continuous(0.0, gas, 0.0)).unwrap();
        let (speed, tiles) = (s.info.speed, s.info.tiles_visited);
        if REFERENCE.iter().any(|a| a.step == step) {
            out.push((speed, tiles, env.episode_return()));
        }
        if step == 50 {
            // Reference hull position at step 50: (222.4153, −28.1778).
            let hull = env.car_view().unwrap().hull;
            let miss = (hull.x - 222.4153).hypot(hull.y + 28.1778);
            assert!(miss < 1.0, "hull at step 50: ({}, {})", hull.x, hull.y);
        }
    }
    out
}

#[test]
fn straight_rollout_follows_the_reference() {
    let ours = rollout(physics_only());
    for (a, &(speed, tiles, ret)) in REFERENCE.iter().zip(&ours) {
        eprintln!(
            "step {:>3}: speed {:.4} (ref {:.4}), tiles {} (ref {}), return {:.4} (ref {:.4})",
            a.step, speed, a.speed, tiles, a.tiles, ret, a.episode_return
        );
    }
    for (a, &(speed, tiles, ret)) in REFERENCE.iter().zip(&ours) {
        // Tolerances: 0.5% of speed (rapier's solver is not Box2D's), ±1 tile and the return
        // that goes with it (one tile is 1000/319 = 3.13).
        assert!(
            (speed - a.speed).abs() <= 0.005 * a.speed,
            "step {} speed {speed}",
            a.step
        );
        assert!(
            tiles.abs_diff(a.tiles) <= 1,
            "step {} tiles {tiles}",
            a.step
        );
        assert!(
            (ret - a.episode_return).abs() <= 3.2,
            "step {} return {ret}",
            a.step
        );
    }
}

#[test]
fn reset_step_visits_the_first_two_tiles_and_pays_them_in_step_one() {
    let mut env = CarRacing::new(physics_only());
    env.reset(0);
    assert_eq!(env.info().unwrap().tiles_visited, 2);
    assert!((env.score() - 2000.0 / 319.0).abs() < 1e-12);
    assert!((env.time() - 0.02).abs() < 1e-15);
    let wheel_tiles = env.wheel_tiles().unwrap().clone();
    assert_eq!(wheel_tiles, [vec![1], vec![1], vec![0], vec![0]]);
    let first = env.step(Action::GymDiscrete(0)).unwrap().reward;
    assert!((first - (2000.0 / 319.0 - 0.1)).abs() < 1e-12, "{first}");
    assert!((first - 6.1696).abs() < 5e-5);
    for _ in 0..4 {
        let r = env.step(Action::GymDiscrete(0)).unwrap().reward;
        assert!((r + 0.1).abs() < 1e-12, "{r}");
    }
}

#[test]
fn coasting_off_the_playfield_costs_one_hundred_and_ends_the_episode() {
    let mut env = CarRacing::new(EnvOptions {
        max_episode_steps: None,
        ..physics_only()
    });
    env.reset(0);
    let mut last = None;
    for step in 1..=1500 {
        let gas = if step <= 60 { 1.0 } else { 0.0 };
        let s = env.step(continuous(0.0, gas, 0.0)).unwrap();
        if s.terminated {
            last = Some((step, s.reward, s.info.lap_finished));
            break;
        }
    }
    let (step, reward, lap) = last.expect("the coasting car leaves the playfield");
    assert_eq!(reward, -100.0);
    assert_eq!(lap, Some(false));
    assert!(step > 200, "left at step {step}");
    // Stepping after termination is allowed (the seed code relies on it).
    assert!(env.step(continuous(0.0, 0.0, 0.0)).is_ok());
}

#[test]
fn displaced_car_leaves_the_playfield_at_once() {
    let mut env = CarRacing::new(physics_only());
    env.reset(3);
    env.displace_car(0.0, 400.0, [0.0, 0.0]).unwrap();
    let s = env.step(continuous(0.0, 0.0, 0.0)).unwrap();
    assert!(s.terminated && s.reward == -100.0 && s.info.on_grass);
}

#[test]
fn time_limit_truncates() {
    let mut env = CarRacing::new(EnvOptions {
        max_episode_steps: Some(5),
        ..physics_only()
    });
    env.reset(1);
    let flags: Vec<bool> = (0..6)
        .map(|_| env.step(Action::GymDiscrete(3)).unwrap().truncated)
        .collect();
    assert_eq!(flags, [false, false, false, false, true, true]);
}

fn trajectory(seed: u64) -> Vec<(u64, u64, u64)> {
    let mut env = CarRacing::new(physics_only());
    env.reset(seed);
    (0..300)
        .map(|k| {
            let action = Action::Paper((k * 7 + k / 13) % 12);
            let r = env.step(action).unwrap().reward;
            let hull = env.car_view().unwrap().hull;
            (r.to_bits(), hull.x.to_bits(), hull.angle.to_bits())
        })
        .collect()
}

#[test]
fn same_seed_and_actions_give_identical_runs_across_threads() {
    let here = trajectory(5);
    let threads: Vec<_> = (0..2)
        .map(|_| std::thread::spawn(|| trajectory(5)))
        .collect();
    for t in threads {
        assert_eq!(t.join().unwrap(), here);
    }
    assert_ne!(trajectory(6), here);
}

#[test]
fn bad_actions_are_refused_and_stepping_needs_a_reset() {
    let mut env = CarRacing::new(physics_only());
    assert_eq!(
        env.step(Action::GymDiscrete(0)).unwrap_err(),
        EnvError::NotReset
    );
    env.reset(0);
    assert!(matches!(
        env.step(continuous(f64::NAN, 0.0, 0.0)),
        Err(EnvError::Action(_))
    ));
    assert!(matches!(
        env.step(Action::Paper(99)),
        Err(EnvError::Action(_))
    ));
    // Out-of-range values are clamped, not refused.
    assert!(env.step(continuous(5.0, 2.0, -1.0)).is_ok());
}

#[test]
fn lap_rules_differ_only_in_option() {
    let fixed = EnvOptions {
        lap_rule: LapRule::Fixed,
        ..physics_only()
    };
    // Far from a lap, both rules leave a short drive untouched.
    let mut a = CarRacing::new(fixed);
    let mut b = CarRacing::new(physics_only());
    a.reset(2);
    b.reset(2);
    for _ in 0..50 {
        let ra = a.step(Action::GymDiscrete(3)).unwrap().reward;
        let rb = b.step(Action::GymDiscrete(3)).unwrap().reward;
        assert_eq!(ra, rb);
    }
}
