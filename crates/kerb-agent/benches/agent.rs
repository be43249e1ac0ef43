//! Agent micro-benchmarks: act (batch-1 forward + argmax), one full Double DQN update
//! (sample, two next-state forwards, forward + backward, Adam) at batch 10 and 64, and one
//! Polyak target step (what `target_update_tau` below 1 adds to every sync).
//!
//! Run with `cargo bench --bench agent`. It pins candle to one thread (`RAYON_NUM_THREADS=1`
//! unless already set) and prints the median with the 10th and 90th percentiles.
//! `KERB_BENCH_THREADS=N` (default 1) lets an update run its batch's shards (the `kerb`
//! preset has 2) on up to N threads, as `kerb train --threads N` does.

use kerb_agent::run::Preset;
use kerb_agent::{AgentConfig, DdqnAgent};
use kerb_env::Pcg64;
use std::time::Instant;

/// Median, p10 and p90 in milliseconds of `runs` timed calls after `warmup` untimed ones.
fn time_ms(warmup: usize, runs: usize, mut f: impl FnMut()) -> (f64, f64, f64) {
    for _ in 0..warmup {
        f();
    }
    let mut samples: Vec<f64> = (0..runs)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    let at = |q: f64| samples[((runs - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.1), at(0.9))
}

/// An agent with `transitions` random transitions stored and learning enabled.
fn filled_agent(mut config: AgentConfig, batch: usize, transitions: usize) -> (DdqnAgent, Vec<u8>) {
    config.batch_size = batch;
    config.learning_starts = 0;
    let mut agent = DdqnAgent::new(&config, 0).expect("agent");
    let len = agent.online().geometry().state_len();
    let mut rng = Pcg64::from_seed(1);
    let mut state = |_: usize| -> Vec<u8> { (0..len).map(|_| rng.below(256) as u8).collect() };
    for t in 0..transitions {
        let (s, n) = (state(t), state(t));
        agent
            .remember(&s, t % 12, -0.1, &n, false, t % 50 == 49)
            .expect("remember");
    }
    let probe = state(0);
    (agent, probe)
}

fn report(name: &str, (median, p10, p90): (f64, f64, f64)) {
    println!("{name:<36} median {median:8.3} ms   p10 {p10:8.3}   p90 {p90:8.3}");
}

/// Whether the benchmark `name` is selected by `KERB_BENCH_ONLY` (a substring; all when unset),
/// so a profiler can watch one of them.
fn selected(name: &str) -> bool {
    std::env::var("KERB_BENCH_ONLY").map_or(true, |only| name.contains(&only))
}

fn main() {
    // SAFETY: single-threaded here, before any candle call; the same defaults as `kerb`.
    unsafe { kerb_agent::process::set_process_defaults() };
    let runs: usize = std::env::var("KERB_BENCH_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(200);
    let threads: usize = std::env::var("KERB_BENCH_THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    for preset in [Preset::Seed, Preset::Kerb] {
        let config = preset.hyperparameters().agent;
        let (mut agent, probe) = filled_agent(config.clone(), 10, 256);
        let shape = agent.online().geometry();
        let tag = format!(
            "{} {}x{}x{} {}sh/{}t",
            preset.name(),
            shape.channels,
            shape.height,
            shape.width,
            config.update_shards,
            threads
        );
        let name = format!("{tag} act");
        if selected(&name) {
            report(
                &name,
                time_ms(50, runs * 5, || {
                    agent.act(&probe).expect("act");
                }),
            );
        }
        for batch in [10, 64] {
            let name = format!("{tag} update b{batch}");
            if !selected(&name) {
                continue;
            }
            let (mut agent, _) = filled_agent(config.clone(), batch, 256);
            agent.set_threads(threads);
            report(
                &name,
                time_ms(10, runs, || {
                    agent.train_step().expect("update");
                }),
            );
        }
        let name = format!("{tag} Polyak step");
        if selected(&name) {
            let mut polyak = config.clone();
            polyak.target_update_tau = 0.001;
            let (mut agent, _) = filled_agent(polyak, 10, 256);
            report(
                &name,
                time_ms(50, runs * 5, || {
                    agent.sync_target().expect("target step");
                }),
            );
        }
    }
}
