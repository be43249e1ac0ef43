//! `kerb experiment run` and `kerb experiment report`: an experiment on this machine. Every
//! arm × seed is a `kerb train` run directory under `DIR/runs/ARM/seed-N`, its policy played on
//! the protocol's track sets (`eval_SET.csv` beside it), and the experiment's summary, report
//! and episode table rewritten in `DIR` after each run. Everything lives in files written at
//! episode boundaries or renamed into place once complete, so a stopped or killed experiment
//! resumes where it was, and its runs equal uninterrupted ones. An experiment that extends an
//! earlier one (`extends`, that experiment's directory relative to this one's) trains only its
//! own seeds and reads the earlier seeds' runs from the earlier directory.

use super::eval_cmd::{evaluate_to_csv, policy_checkpoints};
use super::train_cmd::{
    Display, EPISODES_CSV, EVALUATIONS_CSV, EvaluationCsvRow, RUN_FILE, RunFile, read_run_file,
    start_run, train_run,
};
use super::{ExperimentReportArgs, ExperimentRunArgs};
use anyhow::{Context, bail};
use kerb_agent::experiment::stats;
use kerb_agent::experiment::summary::{Ending, RunFacts};
use kerb_agent::experiment::{
    ArmSpec, ExperimentSpec, ExperimentSummary, RunResult, check_extension_keys,
};
use kerb_agent::run::eval::TrackSet;
use kerb_agent::run::policy::POLICY_FILE;
use kerb_agent::run::train::choose_policy;
use kerb_agent::run::{CancelToken, EpisodeRecord, EvalRequest, Policy};
use kerb_plot::experiment::{ArmCurve, BandPoint, ExperimentPlot};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};
use std::sync::{Condvar, Mutex};
use std::time::Instant;

/// The experiment's spec as it was frozen before its first run.
const SPEC_FILE: &str = "spec.json";
/// The summary (statistics, verdict) as JSON.
const SUMMARY_FILE: &str = "summary.json";
/// The summary as Markdown tables.
const REPORT_FILE: &str = "report.md";
/// Each arm's validation curve and each run's final score, as a picture.
const CURVES_FILE: &str = "curves.png";
/// Every evaluated episode of every run, one row each.
const EPISODES_FILE: &str = "episodes.csv";
/// Locked while a `kerb experiment run` works on the experiment.
const LOCK_FILE: &str = "lock";
/// A run's wall time so far, summed over the sessions that worked on it.
const WALL_FILE: &str = "wall.json";

/// Runs or resumes the experiment of `args.spec` in `args.out`.
pub(super) fn run(args: &ExperimentRunArgs) -> anyhow::Result<()> {
    let spec = read_spec(&args.spec, &args.out)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("Failed to create {}", args.out.display()))?;
    // Locked before the spec is frozen, so two first starts cannot both write it.
    let _lock = lock(&args.out)?;
    freeze(&args.out, &spec)?;
    // A started experiment always has a summary, saying how many of its runs are done.
    write_outputs(&args.out, &spec)?;
    let parallel = usize::from(args.parallel);
    let threads = args.threads.map_or_else(
        || (kerb_agent::process::available_cores() / parallel).max(1),
        usize::from,
    );
    let queue = WorkQueue::new(&spec);
    let cancel = super::cancel_on_ctrl_c()?;
    let outputs = Mutex::new(());
    let failures = Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..parallel {
            scope.spawn(|| {
                while let Some(i) = queue.next(&cancel) {
                    let work = queue.work[i];
                    let done = work
                        .run(&args.out, &spec, threads, &cancel)
                        .and_then(|done| {
                            if matches!(work, Work::Evaluate { .. }) {
                                let _guard = outputs.lock().expect("no writer panics");
                                write_outputs(&args.out, &spec)?;
                            }
                            Ok(done)
                        });
                    let done = done.unwrap_or_else(|e| {
                        failures
                            .lock()
                            .expect("no writer panics")
                            .push(e.context(work.name()));
                        // The other runs stop at their next step; all of it resumes.
                        cancel.cancel();
                        false
                    });
                    queue.finish(i, done);
                }
            });
        }
    });
    if let Some(e) = failures
        .into_inner()
        .expect("no writer panics")
        .into_iter()
        .next()
    {
        return Err(e);
    }
    let summary = write_outputs(&args.out, &spec)?;
    if cancel.is_cancelled() {
        eprintln!(
            "stopped with {} of {} runs done; run the same command again to resume",
            summary.runs_done, summary.runs_total
        );
    } else if summary.runs_done < summary.runs_total {
        eprintln!(
            "this experiment's runs are done, {} of {} with the experiment it extends; `kerb experiment report {}` once that one's are",
            summary.runs_done,
            summary.runs_total,
            args.out.display()
        );
    } else {
        print!("{}", kerb_agent::experiment::report::markdown(&summary));
    }
    Ok(())
}

/// One piece of an experiment's work.
#[derive(Clone, Copy)]
enum Work<'a> {
    /// Train an arm's seed (an arm that trains like no earlier arm).
    Train { arm: &'a ArmSpec, seed: u64 },
    /// Choose an arm's policy from its seed's run (its own, or the run it shares with
    /// `owner`) and evaluate it.
    Evaluate {
        arm: &'a ArmSpec,
        owner: &'a ArmSpec,
        seed: u64,
    },
}

impl Work<'_> {
    fn name(&self) -> String {
        match self {
            Work::Train { arm, seed } => format!("training arm {} seed {seed}", arm.name),
            Work::Evaluate { arm, seed, .. } => format!("evaluating arm {} seed {seed}", arm.name),
        }
    }

    /// Does the work as far as it still needs doing; true once it is all done, false when a
    /// cancel stopped it (what it finished stays).
    fn run(
        &self,
        dir: &Path,
        spec: &ExperimentSpec,
        threads: usize,
        cancel: &CancelToken,
    ) -> anyhow::Result<bool> {
        let (cell, started) = match self {
            Work::Train { arm, seed } | Work::Evaluate { arm, seed, .. } => {
                (run_dir(dir, &arm.name, *seed), Instant::now())
            }
        };
        let done = match *self {
            Work::Train { arm, seed } => train(&cell, spec, arm, seed, threads, cancel),
            Work::Evaluate { arm, owner, seed } => {
                let training = run_dir(dir, &owner.name, seed);
                evaluate(&cell, &training, spec, arm, seed, threads, cancel)
            }
        };
        add_wall_time(&cell, started.elapsed().as_secs_f64())?;
        done
    }
}

/// How far a piece of work has come.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Progress {
    Waiting,
    Running,
    Done,
    Stopped,
}

/// The experiment's work in the order it is taken: each seed's trainings, then its
/// evaluations, each of which waits for the training it plays.
struct WorkQueue<'a> {
    work: Vec<Work<'a>>,
    /// For each piece, the piece it waits for.
    after: Vec<Option<usize>>,
    progress: Mutex<Vec<Progress>>,
    changed: Condvar,
}

impl<'a> WorkQueue<'a> {
    fn new(spec: &'a ExperimentSpec) -> Self {
        let mut work = Vec::new();
        let mut after = Vec::new();
        for &seed in &spec.seeds {
            let first = work.len();
            for arm in spec
                .arms
                .iter()
                .filter(|a| spec.training_owner(a).name == a.name)
            {
                work.push(Work::Train { arm, seed });
                after.push(None);
            }
            for arm in &spec.arms {
                let owner = spec.training_owner(arm);
                let training = work[first..]
                    .iter()
                    .position(|w| matches!(w, Work::Train { arm, .. } if arm.name == owner.name));
                work.push(Work::Evaluate { arm, owner, seed });
                after.push(training.map(|t| first + t));
            }
        }
        let progress = Mutex::new(vec![Progress::Waiting; work.len()]);
        WorkQueue {
            work,
            after,
            progress,
            changed: Condvar::new(),
        }
    }

    /// The first waiting piece whose training is done, once there is one; none when nothing
    /// is left that can run.
    fn next(&self, cancel: &CancelToken) -> Option<usize> {
        let mut progress = self.progress.lock().expect("no worker panics");
        loop {
            if cancel.is_cancelled() {
                return None;
            }
            let ready = (0..self.work.len()).find(|&i| {
                progress[i] == Progress::Waiting
                    && self.after[i].is_none_or(|t| progress[t] == Progress::Done)
            });
            if let Some(i) = ready {
                progress[i] = Progress::Running;
                return Some(i);
            }
            let blocked = (0..self.work.len()).any(|i| {
                progress[i] == Progress::Waiting
                    && self.after[i].is_some_and(|t| progress[t] != Progress::Stopped)
            });
            if !blocked {
                return None;
            }
            progress = self.changed.wait(progress).expect("no worker panics");
        }
    }

    fn finish(&self, i: usize, done: bool) {
        let mut progress = self.progress.lock().expect("no worker panics");
        progress[i] = if done {
            Progress::Done
        } else {
            Progress::Stopped
        };
        self.changed.notify_all();
    }
}

/// Prints the report of experiment directory `args.dir`, rewriting its summary files.
pub(super) fn report(args: &ExperimentReportArgs) -> anyhow::Result<()> {
    let spec = read_frozen(&args.dir)?;
    let summary = write_outputs(&args.dir, &spec)?;
    print!("{}", kerb_agent::experiment::report::markdown(&summary));
    Ok(())
}

/// A spec file, TOML or (named `.json`) JSON, for the experiment directory `dir`: validated,
/// and, when it extends an earlier experiment, completed from that one's frozen spec.
fn read_spec(path: &Path, dir: &Path) -> anyhow::Result<ExperimentSpec> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("Failed to read {}", path.display()))?;
    let not_a_spec = || format!("{} is not a spec", path.display());
    let (spec, keys): (ExperimentSpec, Vec<String>) =
        if path.extension().is_some_and(|e| e == "json") {
            let value: serde_json::Map<String, serde_json::Value> =
                serde_json::from_str(&text).with_context(not_a_spec)?;
            let keys = value.keys().cloned().collect();
            (
                serde_json::from_value(value.into()).with_context(not_a_spec)?,
                keys,
            )
        } else {
            let table: toml::Table = toml::from_str(&text).with_context(not_a_spec)?;
            let keys = table.keys().cloned().collect();
            (toml::from_str(&text).with_context(not_a_spec)?, keys)
        };
    let cannot_run = || format!("{} cannot run", path.display());
    check_extension_keys(keys.iter().map(String::as_str)).with_context(cannot_run)?;
    let spec = match &spec.extends {
        Some(earlier) => {
            let earlier = read_frozen(&earlier_dir(dir, earlier)).with_context(cannot_run)?;
            spec.extend(&earlier)
        }
        None => spec.validate().map(|()| spec),
    };
    spec.with_context(cannot_run)
}

/// The directory of the experiment that the experiment in `dir` extends, `earlier` relative
/// to `dir`. Resolved by the path's text: `dir` need not exist yet (it is made only for a
/// spec that can run), and `..` then cannot be left to the file system.
fn earlier_dir(dir: &Path, earlier: &str) -> PathBuf {
    let mut path = PathBuf::new();
    for part in dir.join(earlier).components() {
        match part {
            Component::ParentDir
                if matches!(path.components().next_back(), Some(Component::Normal(_))) =>
            {
                path.pop();
            }
            Component::CurDir => {}
            part => path.push(part),
        }
    }
    path
}

/// The spec frozen in experiment directory `dir`.
fn read_frozen(dir: &Path) -> anyhow::Result<ExperimentSpec> {
    let path = dir.join(SPEC_FILE);
    if !path.exists() {
        bail!("{} holds no experiment (no {SPEC_FILE})", dir.display());
    }
    read_json(&path)
}

/// The directory each reported seed's runs are in: the experiment's own for its seeds, the
/// earlier experiments' for the seeds it extends; in [`ExperimentSpec::all_seeds`] order.
fn seed_dirs(dir: &Path, spec: &ExperimentSpec) -> anyhow::Result<Vec<(u64, PathBuf)>> {
    let mut dirs = match &spec.extends {
        Some(earlier) => {
            let earlier = earlier_dir(dir, earlier);
            seed_dirs(&earlier, &read_frozen(&earlier)?)?
        }
        None => Vec::new(),
    };
    dirs.extend(spec.seeds.iter().map(|&seed| (seed, dir.to_path_buf())));
    Ok(dirs)
}

/// Records `spec` in `dir` before anything runs, or checks that `dir` holds this same spec:
/// an experiment's spec and decision cannot change once it has started.
fn freeze(dir: &Path, spec: &ExperimentSpec) -> anyhow::Result<()> {
    let path = dir.join(SPEC_FILE);
    if path.exists() {
        let frozen: ExperimentSpec = read_json(&path)?;
        if &frozen != spec {
            bail!(
                "{} holds experiment `{}` with another spec; a changed spec is a new experiment (another --out)",
                dir.display(),
                frozen.name
            );
        }
        return Ok(());
    }
    write_atomically(&path, &serde_json::to_vec_pretty(spec)?)
}

/// Holds `dir`'s lock until the returned file is dropped: two processes working on one
/// experiment would train the same run directories at once. The operating system drops the
/// lock of a process that dies, however it dies.
fn lock(dir: &Path) -> anyhow::Result<std::fs::File> {
    let path = dir.join(LOCK_FILE);
    let file = std::fs::File::create(&path)
        .with_context(|| format!("Failed to create {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => bail!(
            "another kerb is running the experiment in {}; wait for it or stop it first",
            dir.display()
        ),
        Err(std::fs::TryLockError::Error(e)) => {
            Err(e).with_context(|| format!("Failed to lock {}", path.display()))
        }
    }
}

/// The run directory of an arm's seed.
fn run_dir(dir: &Path, arm: &str, seed: u64) -> PathBuf {
    dir.join("runs").join(arm).join(format!("seed-{seed}"))
}

/// A run's evaluation of its policy on one track set.
fn eval_csv(run_dir: &Path, set: TrackSet) -> PathBuf {
    run_dir.join(format!("eval_{set}.csv"))
}

/// Trains an arm's seed in its run directory `run_dir`, new or resumed; true once it has
/// finished (its `policy.json` written).
fn train(
    run_dir: &Path,
    spec: &ExperimentSpec,
    arm: &ArmSpec,
    seed: u64,
    threads: usize,
    cancel: &CancelToken,
) -> anyhow::Result<bool> {
    if run_dir.join(POLICY_FILE).exists() {
        return Ok(true);
    }
    let resume = run_dir.join(RUN_FILE).exists();
    if !resume {
        let hyperparameters = spec.hyperparameters(arm)?;
        start_run(
            run_dir,
            &RunFile {
                preset: arm.preset,
                seed,
                hyperparameters,
            },
        )?;
    }
    let run = read_run_file(run_dir)?;
    let display = Display {
        bar: false,
        label: format!("{} seed {seed}: ", arm.name),
    };
    let outcome = train_run(run_dir, &run, resume, threads, &display, cancel)?;
    Ok(outcome.policy.is_some())
}

/// Chooses arm `arm`'s policy for seed `seed` from the finished run in `training` (its own
/// run directory `cell`, or the run it shares), records it in `cell`, and plays it on every
/// track set of the protocol; true once every set is played.
fn evaluate(
    cell: &Path,
    training: &Path,
    spec: &ExperimentSpec,
    arm: &ArmSpec,
    seed: u64,
    threads: usize,
    cancel: &CancelToken,
) -> anyhow::Result<bool> {
    if !cell.join(POLICY_FILE).exists() {
        let hyperparameters = spec.hyperparameters(arm)?;
        std::fs::create_dir_all(cell)
            .with_context(|| format!("Failed to create {}", cell.display()))?;
        let Some(policy) = choose_policy(training, &hyperparameters, threads, cancel)? else {
            return Ok(false);
        };
        policy.write(cell)?;
    }
    let policy = Policy::read(cell)?;
    for tracks in &spec.evaluation.tracks {
        let path = eval_csv(cell, tracks.set);
        if path.exists() {
            continue;
        }
        let (checkpoint, ensemble) = policy_checkpoints(&policy, training);
        let request = EvalRequest {
            checkpoint,
            ensemble,
            episodes: tracks.episodes(),
            seed: tracks.set.first_seed(),
            rules: spec.evaluation.rules,
            action_repeat: None,
            max_episode_steps: None,
            record_gif: None,
            threads,
            domain_randomize: false,
        };
        let partial = path.with_extension("csv.tmp");
        let outcome = evaluate_to_csv(&request, Some(&partial), false, cancel)?;
        let Some(summary) = outcome.summary.filter(|s| s.count == tracks.episodes()) else {
            return Ok(false);
        };
        std::fs::rename(&partial, &path)
            .with_context(|| format!("Failed to write {}", path.display()))?;
        eprintln!(
            "{} seed {seed}: policy {} on {} tracks: {:.1} ± {:.1}",
            arm.name, policy.rule, tracks.set, summary.mean, summary.std
        );
    }
    Ok(true)
}

#[derive(Default, Serialize, Deserialize)]
struct WallTime {
    wall_s: f64,
}

fn add_wall_time(run_dir: &Path, seconds: f64) -> anyhow::Result<()> {
    if !run_dir.exists() {
        return Ok(());
    }
    let path = run_dir.join(WALL_FILE);
    let mut wall: WallTime = if path.exists() {
        read_json(&path)?
    } else {
        WallTime::default()
    };
    wall.wall_s += seconds;
    write_atomically(&path, &serde_json::to_vec(&wall)?)
}

/// The finished runs' results, read from their directories (`seed_dirs`: where each seed's
/// runs are).
fn results(seed_dirs: &[(u64, PathBuf)], spec: &ExperimentSpec) -> anyhow::Result<Vec<RunResult>> {
    let mut results = Vec::new();
    for (seed, dir) in seed_dirs {
        let (seed, dir) = (*seed, dir.as_path());
        for arm in &spec.arms {
            let run_dir = run_dir(dir, &arm.name, seed);
            let sets: Vec<TrackSet> = spec.evaluation.tracks.iter().map(|t| t.set).collect();
            if !sets.iter().all(|&set| eval_csv(&run_dir, set).exists()) {
                continue;
            }
            let mut evaluations = BTreeMap::new();
            for set in sets {
                evaluations.insert(set, read_csv::<EpisodeRecord>(&eval_csv(&run_dir, set))?);
            }
            let owner = spec.training_owner(arm);
            let training_dir = self::run_dir(dir, &owner.name, seed);
            let training = read_csv::<EpisodeRecord>(&training_dir.join(EPISODES_CSV))?;
            let wall: WallTime = read_json(&run_dir.join(WALL_FILE)).unwrap_or_default();
            results.push(RunResult {
                arm: arm.name.clone(),
                run: RunFacts {
                    seed,
                    trained_by: (owner.name != arm.name).then(|| owner.name.clone()),
                    policy: Policy::read(&run_dir)?,
                    episodes_trained: training.len() as u64,
                    decisions: training.iter().map(|e| e.decisions).sum(),
                    wall_s: wall.wall_s,
                },
                evaluations,
            });
        }
    }
    Ok(results)
}

/// One row of the experiment's `episodes.csv`: an evaluation episode of a run's policy.
#[derive(Serialize)]
struct EvaluatedEpisode<'a> {
    arm: &'a str,
    run_seed: u64,
    tracks: TrackSet,
    track_seed: u64,
    episodic_return: f64,
    steps: u64,
    decisions: u64,
    tiles_visited: u64,
    total_tiles: u64,
    end_reason: &'a str,
    ending: &'static str,
}

/// Rewrites `summary.json`, `report.md` and `episodes.csv` from the runs finished so far.
fn write_outputs(dir: &Path, spec: &ExperimentSpec) -> anyhow::Result<ExperimentSummary> {
    let seed_dirs = seed_dirs(dir, spec)?;
    let results = results(&seed_dirs, spec)?;
    let summary = kerb_agent::experiment::summarize(spec, &results);
    write_atomically(
        &dir.join(SUMMARY_FILE),
        &serde_json::to_vec_pretty(&summary)?,
    )?;
    write_atomically(
        &dir.join(REPORT_FILE),
        kerb_agent::experiment::report::markdown(&summary).as_bytes(),
    )?;
    let mut table = csv::Writer::from_writer(Vec::new());
    for result in &results {
        for (set, records) in &result.evaluations {
            for r in records {
                table.serialize(EvaluatedEpisode {
                    arm: &result.arm,
                    run_seed: result.run.seed,
                    tracks: *set,
                    track_seed: r.seed,
                    episodic_return: r.episodic_return,
                    steps: r.steps,
                    decisions: r.decisions,
                    tiles_visited: r.tiles_visited,
                    total_tiles: r.total_tiles,
                    end_reason: &r.end_reason,
                    ending: Ending::of(r).into(),
                })?;
            }
        }
    }
    let table = table
        .into_inner()
        .context("Failed to write the episode table")?;
    write_atomically(&dir.join(EPISODES_FILE), &table)?;
    let plot = curves(&seed_dirs, spec, &summary)?;
    write_atomically(&dir.join(CURVES_FILE), &plot.to_png()?)?;
    Ok(summary)
}

/// The experiment's picture: each arm's in-training validations over its seeds (read from
/// its runs' `training_evaluations.csv`), and each finished run's final score on the
/// reported tracks (`test` when the protocol plays it, else its last set).
fn curves(
    seed_dirs: &[(u64, PathBuf)],
    spec: &ExperimentSpec,
    summary: &ExperimentSummary,
) -> anyhow::Result<ExperimentPlot> {
    let reported = spec
        .evaluation
        .tracks
        .iter()
        .map(|t| t.set)
        .find(|s| *s == TrackSet::Test)
        .or(spec.evaluation.tracks.last().map(|t| t.set));
    let mut arms = Vec::new();
    for (arm, arm_summary) in spec.arms.iter().zip(&summary.arms) {
        let owner = spec.training_owner(arm);
        let mut by_episode: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
        for (seed, dir) in seed_dirs {
            let path = run_dir(dir, &owner.name, *seed).join(EVALUATIONS_CSV);
            if path.exists() {
                for row in read_csv::<EvaluationCsvRow>(&path)? {
                    by_episode.entry(row.episode).or_default().push(row.mean);
                }
            }
        }
        let validations = by_episode
            .into_iter()
            .map(|(episode, means)| {
                let mean = stats::mean(&means);
                let band = stats::bootstrap_mean_interval(&means);
                BandPoint {
                    episode: episode as f64,
                    mean,
                    low: band.map_or(mean, |b| b.low),
                    high: band.map_or(mean, |b| b.high),
                }
            })
            .collect();
        let finals = arm_summary
            .runs
            .iter()
            .filter_map(|run| {
                let score = run.tracks.iter().find(|t| Some(t.set) == reported)?;
                Some((run.run.episodes_trained as f64, score.returns.mean))
            })
            .collect();
        arms.push(ArmCurve {
            label: arm.name.clone(),
            validations,
            finals,
        });
    }
    let shown = reported.map_or("none".into(), |s| s.to_string());
    Ok(ExperimentPlot {
        title: format!(
            "{}: validation mean over seeds (95 % band), dots: each run's {shown} score",
            spec.name
        ),
        arms,
    })
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let bytes =
        std::fs::read(path).with_context(|| format!("Failed to read {}", path.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("{} is not valid", path.display()))
}

fn read_csv<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<Vec<T>> {
    csv::Reader::from_path(path)
        .with_context(|| format!("Failed to read {}", path.display()))?
        .deserialize()
        .collect::<Result<_, _>>()
        .with_context(|| format!("{} is not valid", path.display()))
}

/// Writes `path` atomically: a kill leaves the old file or the new.
fn write_atomically(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    kerb_agent::checkpoint::write_atomically(path, bytes)
        .with_context(|| format!("Failed to write {}", path.display()))
}
