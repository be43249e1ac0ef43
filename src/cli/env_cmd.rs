//! `kerb env tracks` and `kerb env bench`.
//!
//! ```text
//! kerb env tracks --seeds 0..200 > tracks.csv
//! kerb env bench --steps 20000 --json
//! ```

use super::{EnvBenchArgs, TracksArgs};
use anyhow::{Context, bail};
use kerb_env::{
    Action, CarRacing, Controls, EnvOptions, FRAME_BYTES, Pcg64, Track, render_observation,
};
use std::ops::Range;
use std::time::{Duration, Instant};

/// Timed repeats of each measurement; the medians are reported.
const REPEATS: usize = 3;
/// Resets timed per repeat.
const RESETS: u64 = 20;
/// Speed the scripted driver holds (units/s), slow enough to stay on most corners.
const CRUISE_SPEED: f64 = 30.0;
/// Centre-line points the driver looks ahead.
const LOOK_AHEAD: usize = 6;

/// Parses `A..B` (B excluded) or a single seed.
fn parse_seeds(text: &str) -> anyhow::Result<Range<u64>> {
    let parse = |s: &str| {
        s.trim()
            .parse::<u64>()
            .with_context(|| format!("bad seed `{s}` in `{text}`"))
    };
    let range = match text.split_once("..") {
        Some((a, b)) => parse(a)?..parse(b)?,
        None => {
            let seed = parse(text)?;
            seed..seed.saturating_add(1)
        }
    };
    if range.is_empty() {
        bail!("seed range `{text}` is empty");
    }
    Ok(range)
}

/// One row of `kerb env tracks`.
#[derive(serde::Serialize)]
struct TrackRow {
    seed: u64,
    tiles: usize,
    curbs: usize,
    /// Centre-line length, 6 decimals.
    length: String,
}

/// Prints the track CSV.
pub(super) fn tracks(args: &TracksArgs) -> anyhow::Result<()> {
    let seeds = parse_seeds(&args.seeds)?;
    let mut out = csv::Writer::from_writer(std::io::stdout().lock());
    for seed in seeds {
        let track = Track::generate(&mut Pcg64::from_seed(seed));
        out.serialize(TrackRow {
            seed,
            tiles: track.tile_count(),
            curbs: track.curb_count(),
            length: format!("{:.6}", track.length()),
        })?;
    }
    out.flush().context("Failed to write the track CSV")?;
    Ok(())
}

/// A scripted driver: steer towards the centre line a few points ahead, hold a modest speed.
/// It keeps the car mostly on the road, so the benchmark sees realistic tile contacts.
fn drive(env: &CarRacing) -> anyhow::Result<Action> {
    let track = env.track()?;
    let car = env.car_view()?;
    let (x, y) = (car.hull.x, car.hull.y);
    let nearest = track
        .points
        .iter()
        .enumerate()
        .min_by(|(_, a), (_, b)| {
            let da = (a.x - x).powi(2) + (a.y - y).powi(2);
            let db = (b.x - x).powi(2) + (b.y - y).powi(2);
            da.total_cmp(&db)
        })
        .map_or(0, |(i, _)| i);
    let target = track.points[(nearest + LOOK_AHEAD) % track.points.len()];
    // Heading of the target in the car frame: the car's nose is +y at `angle`.
    let (dx, dy) = (target.x - x, target.y - y);
    let (c, s) = (car.hull.angle.cos(), car.hull.angle.sin());
    let (lateral, ahead) = (c * dx + s * dy, -s * dx + c * dy);
    let steer = (lateral.atan2(ahead) * 2.0).clamp(-1.0, 1.0);
    let gas = if car.speed < CRUISE_SPEED { 0.5 } else { 0.0 };
    let brake = if car.speed > CRUISE_SPEED * 1.3 {
        0.3
    } else {
        0.0
    };
    Ok(Action::Continuous(Controls { steer, gas, brake }))
}

/// Steps `steps` times with the scripted driver, resetting on episode end; returns steps/s.
fn time_steps(options: &EnvOptions, steps: u64) -> anyhow::Result<Rate> {
    let mut env = CarRacing::new(options.clone());
    let mut seed = 0;
    env.reset(seed);
    let cpu_start = thread_cpu_seconds();
    let start = Instant::now();
    for _ in 0..steps {
        let action = drive(&env)?;
        let step = env.step(action).context("Failed to step the env")?;
        if step.terminated || step.truncated {
            seed += 1;
            env.reset(seed);
        }
    }
    let wall = start.elapsed().as_secs_f64();
    let cpu = cpu_start
        .zip(thread_cpu_seconds())
        .map(|(a, b)| b - a)
        .filter(|&cpu| cpu > 0.0);
    Ok(Rate {
        wall: steps as f64 / wall,
        cpu: cpu.map_or(f64::NAN, |cpu| steps as f64 / cpu),
    })
}

/// Steps per second of wall-clock time, and per second this thread spent on a CPU (the
/// figure that holds up when other work shares the machine).
#[derive(Clone, Copy, Debug)]
struct Rate {
    wall: f64,
    cpu: f64,
}

/// Clock ticks per second of `/proc` CPU times (USER_HZ, 100 on every Linux ABI).
const USER_HZ: f64 = 100.0;

/// CPU seconds (user + system) this thread has used, from `/proc/thread-self/stat`; `None`
/// where that is unavailable. Resolution is one tick (10 ms), so time runs of seconds.
fn thread_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // Fields after the parenthesised command name, which may itself hold spaces.
    let rest = &stat[stat.rfind(')')? + 1..];
    let mut fields = rest.split_whitespace().skip(11);
    let utime: f64 = fields.next()?.parse().ok()?;
    let stime: f64 = fields.next()?.parse().ok()?;
    Some((utime + stime) / USER_HZ)
}

/// Which frames [`time_render`] times.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Frames {
    /// Every step of the scripted drive (full zoom after the first second).
    Driving,
    /// Only the first simulated second of each episode, while the camera zooms in from
    /// 0.1× and the whole track is in view: the renderer's worst case.
    ZoomIn,
}

/// Mean µs per 96×96 observation over the scenes of `steps` physics-only steps of the
/// scripted driver: the renderer's share of a rendered step, timed on its own.
fn time_render(steps: u64, frames: Frames) -> anyhow::Result<f64> {
    let mut env = CarRacing::new(EnvOptions {
        render_observation: false,
        ..EnvOptions::default()
    });
    let mut seed = 0;
    env.reset(seed);
    let mut frame = vec![0u8; FRAME_BYTES];
    let mut spent = Duration::ZERO;
    for _ in 0..steps {
        let action = drive(&env)?;
        let step = env.step(action).context("Failed to step the env")?;
        let ended = step.terminated || step.truncated;
        let zoomed = frames == Frames::ZoomIn && env.scene().is_ok_and(|s| s.time >= 1.0);
        if ended || zoomed {
            seed += 1;
            env.reset(seed);
        }
        let scene = env.scene().context("Failed to get the scene")?;
        let start = Instant::now();
        render_observation(&scene, &mut frame);
        spent += start.elapsed();
    }
    Ok(spent.as_secs_f64() * 1e6 / steps as f64)
}

/// Mean milliseconds of `RESETS` calls of `f` on seeds 0, 1, …
fn time_ms(mut f: impl FnMut(u64)) -> f64 {
    let start = Instant::now();
    for seed in 0..RESETS {
        f(seed);
    }
    start.elapsed().as_secs_f64() * 1e3 / RESETS as f64
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Medians of the benchmark's measurements.
#[derive(Debug, serde::Serialize)]
struct BenchReport {
    steps: u64,
    repeats: usize,
    /// Steps/s with the observation rendered every step.
    steps_per_sec: f64,
    /// The same per CPU-second of the benchmark thread (NaN where /proc is unavailable).
    cpu_steps_per_sec: f64,
    /// Steps/s without rendering.
    physics_steps_per_sec: f64,
    /// The same per CPU-second.
    physics_cpu_steps_per_sec: f64,
    /// µs per 96×96 observation, timed alone.
    render_us: f64,
    /// The same during the zoom-in of each episode's first second (every polygon in view).
    render_zoom_in_us: f64,
    /// One `reset` (track, car, reset step, first render).
    reset_ms: f64,
    /// Track generation alone.
    track_gen_ms: f64,
}

fn measure(steps: u64, render: bool) -> anyhow::Result<BenchReport> {
    let rendered = EnvOptions::default();
    let physics = EnvOptions {
        render_observation: false,
        ..EnvOptions::default()
    };
    let mut physics_rates = Vec::new();
    let mut rendered_rates = Vec::new();
    let mut renders = Vec::new();
    let mut zoom_renders = Vec::new();
    let mut resets = Vec::new();
    let mut tracks = Vec::new();
    for _ in 0..REPEATS {
        physics_rates.push(time_steps(&physics, steps)?);
        if render {
            rendered_rates.push(time_steps(&rendered, steps)?);
            renders.push(time_render(steps, Frames::Driving)?);
            zoom_renders.push(time_render(steps, Frames::ZoomIn)?);
        }
        let reset_options = if render { &rendered } else { &physics };
        let mut env = CarRacing::new(reset_options.clone());
        resets.push(time_ms(|seed| {
            env.reset(seed);
        }));
        tracks.push(time_ms(|seed| {
            Track::generate(&mut Pcg64::from_seed(seed));
        }));
    }
    let wall = |rates: &[Rate]| median(rates.iter().map(|r| r.wall).collect());
    let cpu = |rates: &[Rate]| median(rates.iter().map(|r| r.cpu).collect());
    Ok(BenchReport {
        steps,
        repeats: REPEATS,
        steps_per_sec: if render {
            wall(&rendered_rates)
        } else {
            f64::NAN
        },
        cpu_steps_per_sec: if render {
            cpu(&rendered_rates)
        } else {
            f64::NAN
        },
        physics_steps_per_sec: wall(&physics_rates),
        physics_cpu_steps_per_sec: cpu(&physics_rates),
        render_us: if render { median(renders) } else { f64::NAN },
        render_zoom_in_us: if render {
            median(zoom_renders)
        } else {
            f64::NAN
        },
        reset_ms: median(resets),
        track_gen_ms: median(tracks),
    })
}

/// Runs the env benchmark.
pub(super) fn bench(args: &EnvBenchArgs) -> anyhow::Result<()> {
    if args.steps == 0 {
        bail!("--steps must be at least 1");
    }
    let report = measure(args.steps, true)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} steps × {} repeats (medians)\n  rendered: {:.0} steps/s ({:.0} per CPU-s)\n  physics only: {:.0} steps/s ({:.0} per CPU-s)\n  render alone: {:.1} µs/frame ({:.1} during the zoom-in)\n  reset: {:.3} ms\n  track generation: {:.3} ms",
            report.steps,
            report.repeats,
            report.steps_per_sec,
            report.cpu_steps_per_sec,
            report.physics_steps_per_sec,
            report.physics_cpu_steps_per_sec,
            report.render_us,
            report.render_zoom_in_us,
            report.reset_ms,
            report.track_gen_ms
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_ranges_parse() {
        assert_eq!(parse_seeds("0..200").unwrap(), 0..200);
        assert_eq!(parse_seeds("7").unwrap(), 7..8);
        assert!(parse_seeds("5..5").is_err());
        assert!(parse_seeds("a..3").is_err());
    }

    #[test]
    fn thread_cpu_time_grows_with_work() {
        let before = thread_cpu_seconds().expect("Linux /proc");
        let start = Instant::now();
        let mut after = before;
        // Spin until two ticks of CPU time show up (or give up after two seconds).
        while after - before < 0.015 && start.elapsed().as_secs() < 2 {
            std::hint::black_box((0..10_000u64).sum::<u64>());
            after = thread_cpu_seconds().unwrap();
        }
        assert!(after - before >= 0.015, "{before} -> {after}");
        assert!(after - before <= start.elapsed().as_secs_f64() + 0.02);
    }

    #[test]
    fn scripted_driver_stays_mostly_on_the_road() {
        let mut env = CarRacing::new(EnvOptions {
            render_observation: false,
            ..EnvOptions::default()
        });
        env.reset(0);
        let mut on_road = 0;
        for _ in 0..600 {
            let action = drive(&env).unwrap();
            if !env.step(action).unwrap().info.on_grass {
                on_road += 1;
            }
        }
        assert!(on_road > 500, "on road {on_road}/600");
        assert!(env.info().unwrap().tiles_visited > 60);
    }

    #[test]
    fn zoom_in_frames_are_timed_across_episodes() {
        // 120 frames of at most 50 zoom-in steps each: the timing must survive the resets.
        // (Which is dearer is the benchmark's to report, not a test's to assert.)
        let zoom_in = time_render(120, Frames::ZoomIn).unwrap();
        assert!(zoom_in.is_finite() && zoom_in > 0.0, "{zoom_in}");
    }

    #[test]
    fn physics_benchmark_reports_positive_rates() {
        let report = measure(200, false).unwrap();
        assert!(report.physics_steps_per_sec > 0.0 && report.reset_ms > 0.0);
        assert!(report.steps_per_sec.is_nan() && report.render_us.is_nan());
        assert!(report.render_zoom_in_us.is_nan());
        assert!(report.track_gen_ms > 0.0);
    }
}
