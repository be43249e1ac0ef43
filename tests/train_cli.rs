//! The `kerb train` and `kerb eval` commands end to end: real env, real agent, real files.

#[path = "common/csv_rows.rs"]
mod csv_rows;

use csv_rows::rows_without_wall_time;
use kerb_agent::checkpoint::contents;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

fn kerb(args: &[&str]) -> String {
    kerb_with_env(args, &[])
}

/// `kerb` with extra environment variables (`KERB_NO_AVX512` only where `vars` has it).
fn kerb_with_env(args: &[&str], vars: &[(&str, &str)]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_kerb"))
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        // The kernels are the test's to choose, not the caller's shell's.
        .env_remove("KERB_NO_AVX512")
        .envs(vars.iter().copied())
        .output()
        .expect("kerb runs");
    assert!(
        out.status.success(),
        "kerb {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// The episodes.csv rows without the wall-time column (the only one that is not reproducible).
fn rows(dir: &Path) -> Vec<Vec<String>> {
    rows_without_wall_time(&dir.join("episodes.csv"))
}

const SMALL: &[&str] = &[
    "--preset",
    "seed",
    "--seed",
    "3",
    "--quiet",
    "--set",
    "batch_size=4",
    "--set",
    "learning_starts=8",
];

/// `kerb train` of the small run into `dir`.
fn train_args<'a>(dir: &'a Path, episodes: &'a str) -> Vec<&'a str> {
    let mut args = vec![
        "train",
        "--episodes",
        episodes,
        "--out",
        dir.to_str().unwrap(),
    ];
    args.extend_from_slice(SMALL);
    args
}

/// The small run's 4 episodes into `dir`, validated on one track after each, with each of
/// `settings` (`key=value`) set.
fn validated_run_args<'a>(dir: &'a Path, settings: &[&'a str]) -> Vec<&'a str> {
    let mut args = train_args(dir, "4");
    args.extend_from_slice(&["--set", "eval_interval=1", "--set", "eval_episodes=1"]);
    for setting in settings {
        args.extend_from_slice(&["--set", setting]);
    }
    args
}

fn train(dir: &Path, episodes: &str) {
    kerb(&train_args(dir, episodes));
}

#[test]
fn a_short_run_writes_its_csv_and_checkpoint_and_is_reproducible() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    train(&a, "4");
    train(&b, "4");
    let first = rows(&a);
    assert_eq!(first.len(), 4);
    assert!(first.iter().map(|r| r[0].parse::<u64>().unwrap()).eq(0..4));
    let frames: u64 = first.iter().map(|r| r[2].parse::<u64>().unwrap()).sum();
    assert!(frames > 100, "only {frames} frames");
    assert_eq!(first, rows(&b), "same seed, same episodes");
    assert!(a.join("checkpoints/latest.safetensors").exists());
}

/// `kerb train --preset kerb --seed 0` is the preset's reference run for seed 0
/// (`tests/data/kerb_seed0_reference_episodes.csv`: the first 50 of the 1,150 episodes of
/// `docs/results/ktts0_episodes.csv`, made on an AVX2 machine): its first episodes again, row
/// for row, about 2,200 gradient steps in, so a change to the preset or to its arithmetic fails
/// here. `KERB_NO_AVX512` caps an AVX-512 machine's kernels at AVX2, the ones that made the
/// reference (docs/CHECKPOINTS.md); other architectures have not been compared, so the check
/// is x86-64's.
#[cfg(target_arch = "x86_64")]
#[test]
fn the_kerb_preset_replays_its_reference_run() {
    replay_the_reference_run(&[("KERB_NO_AVX512", "1")]);
}

/// The same replay with every kernel the CPU has: on an AVX-512 machine this is the check that
/// its AVX-512 kernels compute the AVX2 ones' bits through a whole run (elsewhere it repeats
/// the test above). Run it there: `cargo test --release --test train_cli -- --ignored`.
#[cfg(target_arch = "x86_64")]
#[test]
#[ignore = "a check for AVX-512 machines; elsewhere the same as the_kerb_preset_replays_its_reference_run"]
fn the_kerb_preset_replays_its_reference_run_with_every_kernel() {
    replay_the_reference_run(&[]);
}

/// Trains `kerb`-preset seed 0 for 8 episodes under `env` and compares them with the reference.
#[cfg(target_arch = "x86_64")]
fn replay_the_reference_run(env: &[(&str, &str)]) {
    const EPISODES: usize = 8;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let episodes = EPISODES.to_string();
    kerb_with_env(
        &[
            "train",
            "--preset",
            "kerb",
            "--seed",
            "0",
            "--episodes",
            &episodes,
            "--out",
            dir.to_str().unwrap(),
            "--quiet",
        ],
        env,
    );
    let reference =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/kerb_seed0_reference_episodes.csv");
    let expected: Vec<_> = rows_without_wall_time(&reference)
        .into_iter()
        .take(EPISODES)
        .collect();
    assert_eq!(rows(&dir), expected);
}

#[test]
fn resume_continues_without_losing_or_repeating_episodes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    train(&dir, "3");
    kerb(&[
        "train",
        "--resume",
        dir.to_str().unwrap(),
        "--episodes",
        "5",
        "--quiet",
    ]);
    let resumed = rows(&dir);
    let episodes: Vec<u64> = resumed.iter().map(|r| r[0].parse().unwrap()).collect();
    assert_eq!(episodes, vec![0, 1, 2, 3, 4]);
    // Weights, optimiser, ε, RNG and the replay buffer all resume: the stitched run equals an
    // uninterrupted one, row for row.
    let straight = tmp.path().join("straight");
    train(&straight, "5");
    assert_eq!(resumed, rows(&straight));
}

/// Starts `kerb train` into `dir`, waits until `after` episodes are in its CSV, then sends
/// `signal` half an episode's wall time later (inside the next episode, most likely).
fn train_and_signal(dir: &Path, episodes: &str, after: usize, signal: libc::c_int) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_kerb"))
        .args(train_args(dir, episodes))
        .env("RAYON_NUM_THREADS", "1")
        .spawn()
        .expect("kerb runs");
    let deadline = Instant::now() + Duration::from_secs(120);
    let last_wall_time = loop {
        let csv = dir.join("episodes.csv");
        let walls: Vec<f64> = csv::Reader::from_path(&csv)
            .map(|mut r| {
                r.deserialize::<kerb_agent::run::EpisodeRecord>()
                    .map_while(Result::ok)
                    .map(|e| e.wall_time_s)
                    .collect()
            })
            .unwrap_or_default();
        if walls.len() >= after {
            break walls[after - 1];
        }
        assert!(
            Instant::now() < deadline,
            "the run never reached {after} episodes"
        );
        assert!(child.try_wait().unwrap().is_none(), "the run ended early");
        std::thread::sleep(Duration::from_millis(5));
    };
    std::thread::sleep(Duration::from_secs_f64(last_wall_time / 2.0));
    // SAFETY: kill(2) on our own child's pid, which it keeps until we wait for it.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, signal) }, 0);
    let status = child.wait().unwrap();
    assert!(
        status.success() || signal == libc::SIGKILL,
        "{signal}: {status}"
    );
}

#[test]
fn a_run_stopped_mid_episode_by_a_signal_resumes_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let straight = tmp.path().join("straight");
    train(&straight, "6");
    for (signal, after) in [(libc::SIGINT, 2), (libc::SIGTERM, 3), (libc::SIGKILL, 2)] {
        let dir = tmp.path().join(format!("signal{signal}"));
        train_and_signal(&dir, "6", after, signal);
        kerb(&["train", "--resume", dir.to_str().unwrap(), "--quiet"]);
        assert_eq!(rows(&dir), rows(&straight), "signal {signal}");
        assert_eq!(
            contents(&dir.join("checkpoints/latest.safetensors")).unwrap(),
            contents(&straight.join("checkpoints/latest.safetensors")).unwrap(),
            "signal {signal}: the final checkpoints differ"
        );
    }
}

#[test]
fn eval_reports_the_papers_statistics_and_writes_csv() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    train(&dir, "2");
    let csv_path = tmp.path().join("eval.csv");
    let checkpoint = dir.join("checkpoints/latest.safetensors");
    let summary = kerb(&[
        "eval",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--episodes",
        "2",
        "--rules",
        "seed-test",
        "--out",
        csv_path.to_str().unwrap(),
    ]);
    let summary: serde_json::Value = serde_json::from_str(summary.trim()).unwrap();
    assert_eq!(summary["episodes"], 2);
    assert_eq!(summary["rules"], "seed-test");
    let returns: Vec<f64> = csv::Reader::from_path(&csv_path)
        .unwrap()
        .deserialize::<kerb_agent::run::EpisodeRecord>()
        .map(|r| r.unwrap().episodic_return)
        .collect();
    let stats = kerb_agent::run::ReturnSummary::of(&returns).unwrap();
    // Standard rules bring Gymnasium's 1000-step limit with them, so even an agent that never
    // finishes a lap ends its episodes.
    let standard = kerb(&[
        "eval",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--episodes",
        "1",
        "--rules",
        "standard",
        "--out",
        csv_path.to_str().unwrap(),
    ]);
    assert!(standard.contains("\"rules\":\"standard\""));
    let steps: Vec<u64> = csv::Reader::from_path(&csv_path)
        .unwrap()
        .deserialize::<kerb_agent::run::EpisodeRecord>()
        .map(|r| r.unwrap().steps)
        .collect();
    assert!(steps.len() == 1 && steps[0] <= 1000, "{steps:?}");
    assert_eq!(summary["mean"].as_f64().unwrap(), stats.mean);
    assert_eq!(summary["std"].as_f64().unwrap(), stats.std);
    assert_eq!(summary["max"].as_f64().unwrap(), stats.max);
}

#[test]
fn eval_plays_an_ensemble_and_names_its_members() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    train(&dir, "2");
    let checkpoint = dir.join("checkpoints/latest.safetensors");
    let path = checkpoint.to_str().unwrap();
    let eval = |extra: &[&str]| -> serde_json::Value {
        let mut args = vec![
            "eval",
            "--checkpoint",
            path,
            "--episodes",
            "1",
            "--rules",
            "standard",
        ];
        args.extend_from_slice(extra);
        serde_json::from_str(kerb(&args).trim()).unwrap()
    };
    let alone = eval(&[]);
    assert_eq!(alone["ensemble"], serde_json::json!([]));
    // One network twice averages to itself: the same episode, now reported with its member.
    let twice = eval(&["--ensemble", path]);
    assert_eq!(twice["ensemble"], serde_json::json!([path]));
    assert_eq!(twice["mean"], alone["mean"]);
}

#[test]
fn a_finished_run_records_its_policy_and_eval_plays_it_on_named_tracks() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    kerb(&validated_run_args(
        &dir,
        &["checkpoint_interval=1", "policy=top-2"],
    ));
    let policy: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("policy.json")).unwrap()).unwrap();
    assert_eq!(policy["rule"], "top-2");
    let members = policy["members"].as_array().unwrap();
    assert_eq!(members.len(), 2);
    assert!(members[0]["validation_mean"].as_f64() >= members[1]["validation_mean"].as_f64());
    let file = |m: &serde_json::Value| {
        let slot = m["checkpoint"].as_str().unwrap();
        dir.join(format!("checkpoints/{slot}.safetensors"))
    };
    let (first, second) = (file(&members[0]), file(&members[1]));

    let run = dir.to_str().unwrap();
    let by_policy: serde_json::Value = serde_json::from_str(
        kerb(&[
            "eval",
            "--policy",
            run,
            "--tracks",
            "heldout",
            "--episodes",
            "2",
        ])
        .trim(),
    )
    .unwrap();
    assert_eq!(by_policy["seed"], 2_000_300);
    assert_eq!(by_policy["tracks"], "heldout");
    assert_eq!(by_policy["checkpoint"], first.to_str().unwrap());
    assert_eq!(
        by_policy["ensemble"],
        serde_json::json!([second.to_str().unwrap()])
    );
    let by_hand: serde_json::Value = serde_json::from_str(
        kerb(&[
            "eval",
            "--checkpoint",
            first.to_str().unwrap(),
            "--ensemble",
            second.to_str().unwrap(),
            "--seed",
            "2000300",
            "--episodes",
            "2",
        ])
        .trim(),
    )
    .unwrap();
    assert_eq!(by_policy["mean"], by_hand["mean"]);

    let missing = Command::new(env!("CARGO_BIN_EXE_kerb"))
        .args(["eval", "--policy", tmp.path().to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("policy.json"));
}

#[test]
fn a_distil_run_plays_one_student_of_its_top_k_and_a_resume_keeps_it() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let settings = [
        "checkpoint_interval=2",
        "policy=distil-2",
        "distil_updates=40",
    ];
    kerb(&validated_run_args(&dir, &settings));
    let read_policy = || -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(dir.join("policy.json")).unwrap()).unwrap()
    };
    let policy = read_policy();
    assert_eq!(policy["rule"], "distil-2");
    let members = policy["members"].as_array().unwrap();
    assert_eq!(members.len(), 1, "{policy}");
    assert_eq!(members[0]["checkpoint"], "distil-2-40");
    assert_eq!(members[0]["episode"], 4);
    assert!(members[0]["validation_mean"].is_f64());
    let teachers = policy["teachers"].as_array().unwrap();
    assert_eq!(teachers.len(), 2);
    // Every validation kept its checkpoint, though the interval keeps only every other.
    for teacher in teachers {
        let slot = teacher["checkpoint"].as_str().unwrap();
        assert!(dir.join(format!("checkpoints/{slot}.safetensors")).exists());
    }
    let student = dir.join("checkpoints/distil-2-40.safetensors");
    let load = |path: &Path| kerb_agent::ddqn::DdqnAgent::load(path).unwrap();
    let (taught, taught_meta) = load(&student);
    let (first_teacher, _) = load(&dir.join(format!(
        "checkpoints/{}.safetensors",
        teachers[0]["checkpoint"].as_str().unwrap()
    )));
    assert_ne!(taught.online().values(), first_teacher.online().values());

    // `kerb eval --policy` plays the student alone.
    let run = dir.to_str().unwrap();
    let played: serde_json::Value =
        serde_json::from_str(kerb(&["eval", "--policy", run, "--episodes", "1"]).trim()).unwrap();
    assert_eq!(played["checkpoint"], student.to_str().unwrap());
    assert_eq!(played["ensemble"], serde_json::json!([]));

    // A run stopped after training but before its policy was written distils again on
    // resume, to the same bits.
    std::fs::remove_file(dir.join("policy.json")).unwrap();
    std::fs::remove_file(&student).unwrap();
    kerb(&["train", "--resume", run, "--quiet"]);
    assert_eq!(read_policy(), policy);
    let (again, again_meta) = load(&student);
    assert_eq!(again_meta, taught_meta);
    assert_eq!(again.online().values(), taught.online().values());
}

/// (frames, decisions) of each episode in an eval CSV.
fn frames_and_decisions(csv_path: &Path) -> Vec<(u64, u64)> {
    csv::Reader::from_path(csv_path)
        .unwrap()
        .deserialize::<kerb_agent::run::EpisodeRecord>()
        .map(|r| r.unwrap())
        .map(|r| (r.steps, r.decisions))
        .collect()
}

#[test]
fn eval_holds_each_action_for_the_checkpoints_repeat_or_the_one_asked_for() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    train(&dir, "1");
    let checkpoint = dir.join("checkpoints/latest.safetensors");
    let csv_path = tmp.path().join("eval.csv");
    let eval = |extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--checkpoint",
            checkpoint.to_str().unwrap(),
            "--episodes",
            "1",
            "--out",
            csv_path.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        kerb(&args);
        frames_and_decisions(&csv_path)[0]
    };
    // The seed preset trains at 3 frames per decision and names no other for evaluation.
    let (frames, decisions) = eval(&[]);
    assert_eq!(decisions, frames.div_ceil(3), "{frames} frames");
    let (frames, decisions) = eval(&["--action-repeat", "2"]);
    assert_eq!(decisions, frames.div_ceil(2), "{frames} frames");
    let refused = Command::new(env!("CARGO_BIN_EXE_kerb"))
        .args(["eval", "--checkpoint", checkpoint.to_str().unwrap()])
        .args(["--action-repeat", "0"])
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("action-repeat"));
}
