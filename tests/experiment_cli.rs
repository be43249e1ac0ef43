//! `kerb experiment run` and `kerb experiment report` end to end on the committed smoke spec
//! (`experiments/smoke.toml`: 3 arms × 3 seeds of 4 episodes, two arms sharing their runs):
//! real training, real policies, real files; an experiment killed with SIGKILL resumes to the
//! summary of one never interrupted.

#[path = "common/csv_rows.rs"]
mod csv_rows;

use csv_rows::rows_without_wall_time;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn smoke_spec() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/smoke.toml")
}

fn kerb(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_kerb"))
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("kerb runs")
}

fn experiment(spec: &Path, out: &Path, parallel: &str) -> Output {
    kerb(&[
        "experiment",
        "run",
        spec.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--parallel",
        parallel,
        "--threads",
        "1",
    ])
}

fn succeeded(out: Output) -> String {
    assert!(
        out.status.success(),
        "kerb failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// `summary.json` without the wall times, the one thing a resumed run may change.
fn summary_without_times(dir: &Path) -> Value {
    let mut summary: Value =
        serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
    for arm in summary["arms"].as_array_mut().unwrap() {
        for run in arm["runs"].as_array_mut().unwrap() {
            run.as_object_mut().unwrap().remove("wall_s");
        }
    }
    summary
}

/// Starts the smoke experiment in `out`, and kills it with SIGKILL once its first run has
/// recorded its policy (so the kill lands in another run's training or an evaluation). Before
/// the kill, a second process is refused the experiment the first is running.
fn start_and_kill(out: &Path) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_kerb"))
        .args(["experiment", "run", smoke_spec().to_str().unwrap(), "--out"])
        .arg(out)
        .args(["--parallel", "2", "--threads", "1"])
        .env("RAYON_NUM_THREADS", "1")
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("kerb runs");
    let first = out.join("runs/kerb/seed-0/policy.json");
    let deadline = Instant::now() + Duration::from_secs(300);
    while !first.exists() {
        assert!(Instant::now() < deadline, "the first run never finished");
        assert!(
            child.try_wait().unwrap().is_none(),
            "the experiment ended early"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let refused = experiment(&smoke_spec(), out, "1");
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success(),
        "a second process ran the experiment"
    );
    assert!(stderr.contains("another kerb is running"), "{stderr}");
    child.kill().unwrap();
    child.wait().unwrap();
}

#[test]
fn a_killed_experiment_resumes_to_the_summary_of_an_uninterrupted_one() {
    let tmp = tempfile::tempdir().unwrap();
    let straight = tmp.path().join("straight");
    let report = succeeded(experiment(&smoke_spec(), &straight, "2"));
    assert!(
        report.contains("## Experiment `smoke` (9 of 9 runs)"),
        "{report}"
    );
    assert!(
        report.contains("**Decision** (written before the runs)"),
        "{report}"
    );

    let killed = tmp.path().join("killed");
    start_and_kill(&killed);
    let partial = summary_without_times(&killed);
    assert!(partial["runs_done"].as_u64().unwrap() < 9, "{partial}");
    // Resumed one run at a time: the parallelism is speed only.
    succeeded(experiment(&smoke_spec(), &killed, "1"));

    assert_eq!(
        summary_without_times(&killed),
        summary_without_times(&straight)
    );
    assert_eq!(
        std::fs::read(killed.join("episodes.csv")).unwrap(),
        std::fs::read(straight.join("episodes.csv")).unwrap()
    );
    for arm in ["kerb", "gamma-099"] {
        for seed in ["seed-0", "seed-1", "seed-2"] {
            let run = |dir: &Path| dir.join("runs").join(arm).join(seed);
            assert_eq!(
                rows_without_wall_time(&run(&killed).join("episodes.csv")),
                rows_without_wall_time(&run(&straight).join("episodes.csv"))
            );
        }
    }
    let summary = summary_without_times(&straight);
    assert_eq!(summary["runs_done"], 9);
    let verdict = &summary["verdict"];
    assert_eq!(verdict["adopt"], "gamma-099");
    assert_eq!(verdict["tracks"], "heldout");
    let comparison = |arm: &str| -> Value {
        let all = summary["comparisons"].as_array().unwrap();
        all.iter().find(|c| c["arm"] == arm).unwrap().clone()
    };
    let heldout = &comparison("gamma-099")["tracks"][0];
    assert_eq!(heldout["set"], "heldout");
    assert_eq!(heldout["pairs"], 6);
    assert_eq!(verdict["value"], heldout["mean_difference"]);
    let policy = &summary["arms"][0]["runs"][0]["policy"];
    assert_eq!(policy["rule"], "top-2");
    assert_eq!(policy["members"].as_array().unwrap().len(), 2);
    // `kerb-best` plays the best of `kerb`'s own runs: the top-2's first member, alone.
    let best = &summary["arms"][1]["runs"][0];
    assert_eq!(best["trained_by"], "kerb");
    assert_eq!(best["policy"]["rule"], "best");
    assert_eq!(
        best["policy"]["members"][0]["episode"],
        policy["members"][0]["episode"]
    );
    assert_eq!(
        best["decisions"],
        summary["arms"][0]["runs"][0]["decisions"]
    );
    assert!(!straight.join("runs/kerb-best/seed-0/episodes.csv").exists());

    let picture = std::fs::read(straight.join("curves.png")).unwrap();
    assert!(
        picture.starts_with(b"\x89PNG\r\n\x1a\n"),
        "curves.png is a PNG"
    );

    // The report command reprints what the run wrote.
    let reprinted = succeeded(kerb(&["experiment", "report", straight.to_str().unwrap()]));
    assert_eq!(
        reprinted,
        std::fs::read_to_string(straight.join("report.md")).unwrap()
    );
    assert_eq!(reprinted, report);
}

#[test]
fn a_spec_that_cannot_run_is_refused_with_its_field_named() {
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(smoke_spec()).unwrap();
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, text.replace("gamma = 0.99", "gamma = 7")).unwrap();
    let out = experiment(&bad, &tmp.path().join("bad"), "1");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("arms[2].set.gamma"), "{stderr}");
    assert!(
        !tmp.path().join("bad").exists(),
        "nothing is written for a spec that cannot run"
    );

    let unknown = tmp.path().join("unknown.toml");
    std::fs::write(&unknown, text.replace("[decision]", "[decison]")).unwrap();
    let out = experiment(&unknown, &tmp.path().join("unknown"), "1");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("decison"),
        "{stderr}"
    );
}

#[test]
fn a_started_experiment_keeps_its_spec() {
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(smoke_spec()).unwrap();
    let one_run = tmp.path().join("one.toml");
    std::fs::write(
        &one_run,
        text.replace("seeds = [0, 1, 2]", "seeds = [0]")
            .replace("episodes = 4", "episodes = 2"),
    )
    .unwrap();
    let dir = tmp.path().join("exp");
    succeeded(experiment(&one_run, &dir, "2"));
    let changed = tmp.path().join("changed.toml");
    std::fs::write(
        &changed,
        std::fs::read_to_string(&one_run)
            .unwrap()
            .replace("over = \"kerb\"", "over = \"kerb\"\nabove = 5.0"),
    )
    .unwrap();
    let out = experiment(&changed, &dir, "1");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a changed decision was accepted");
    assert!(stderr.contains("another spec"), "{stderr}");
    // The same spec again resumes a finished experiment: nothing to do, the same report.
    let again = succeeded(experiment(&one_run, &dir, "1"));
    assert_eq!(
        again,
        std::fs::read_to_string(dir.join("report.md")).unwrap()
    );
}

/// The summary without what differs between an experiment and its extension by design.
fn summary_without_times_or_name(dir: &Path) -> Value {
    let mut summary = summary_without_times(dir);
    summary.as_object_mut().unwrap().remove("name");
    summary
}

#[test]
fn an_extension_reports_every_seed_as_one_experiment_of_them_all() {
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(smoke_spec())
        .unwrap()
        .replace("episodes = 4", "episodes = 2");
    let spec = |name: &str, text: String| {
        let path = tmp.path().join(name);
        std::fs::write(&path, text).unwrap();
        path
    };
    let first = spec(
        "first.toml",
        text.replace("seeds = [0, 1, 2]", "seeds = [0]"),
    );
    let both = spec(
        "both.toml",
        text.replace("seeds = [0, 1, 2]", "seeds = [0, 1]"),
    );
    let more = spec(
        "more.toml",
        "name = \"more\"\nextends = \"../first\"\nseeds = [1]\n".into(),
    );
    succeeded(experiment(&first, &tmp.path().join("first"), "2"));
    let report = succeeded(experiment(&more, &tmp.path().join("more"), "2"));
    succeeded(experiment(&both, &tmp.path().join("both"), "2"));

    assert!(
        report.contains("## Experiment `more` (6 of 6 runs)"),
        "{report}"
    );
    assert_eq!(
        summary_without_times_or_name(&tmp.path().join("more")),
        summary_without_times_or_name(&tmp.path().join("both"))
    );
    let more_dir = tmp.path().join("more");
    assert!(more_dir.join("runs/kerb/seed-1/policy.json").exists());
    assert!(
        !more_dir.join("runs/kerb/seed-0").exists(),
        "the extension trained a seed it extends"
    );
    let frozen: Value =
        serde_json::from_slice(&std::fs::read(more_dir.join("spec.json")).unwrap()).unwrap();
    assert_eq!(frozen["extended_seeds"], serde_json::json!([0]));
    assert_eq!(frozen["arms"].as_array().unwrap().len(), 3);

    // An extension trains as the experiment it extends: it gives no arms, and no old seed.
    let arms = spec(
        "arms.toml",
        "name = \"arms\"\nextends = \"../first\"\nseeds = [1]\n\n[[arms]]\nname = \"x\"\npreset = \"kerb\"\n".into(),
    );
    let again = spec(
        "again.toml",
        "name = \"again\"\nextends = \"../first\"\nseeds = [0]\n".into(),
    );
    let nowhere = spec(
        "nowhere.toml",
        "name = \"nowhere\"\nextends = \"../none\"\nseeds = [1]\n".into(),
    );
    for (path, says) in [
        (&arms, "arms: an extension has the arms"),
        (
            &again,
            "seeds: seed 0 is a seed of the experiment this one extends",
        ),
        (&nowhere, "holds no experiment"),
    ] {
        let out = experiment(path, &tmp.path().join("refused"), "1");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(says), "{stderr}");
    }
}
