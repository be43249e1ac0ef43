//! `kerb train`: the training runner with a progress bar and CSV files, in a run directory
//! that `--resume` continues.

use super::TrainArgs;
use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use kerb_agent::run::events::EvaluationRecord;
use kerb_agent::run::train::{TrainRequest, completed_episodes, latest_checkpoint};
use kerb_agent::run::{
    CancelToken, EpisodeRecord, EpisodeRules, Hyperparameters, Policy, Preset, RunEvent,
    TrainOutcome,
};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::fs::{File, OpenOptions};
use std::path::Path;
use std::time::Instant;

/// What `kerb train` records about a run so `--resume` can continue it.
#[derive(Debug, Serialize, Deserialize)]
pub(super) struct RunFile {
    /// The preset the hyperparameters started from.
    pub(super) preset: Preset,
    /// The run seed.
    pub(super) seed: u64,
    /// The resolved hyperparameters.
    pub(super) hyperparameters: Hyperparameters,
}

pub(super) const RUN_FILE: &str = "run.json";
/// The training episodes of a run directory, one row per episode.
pub(super) const EPISODES_CSV: &str = "episodes.csv";
/// The in-training evaluations of a run directory, one row per evaluation (`kerb plot` reads it).
pub(super) const EVALUATIONS_CSV: &str = "training_evaluations.csv";

/// Trains from the command line.
pub(super) fn train(args: &TrainArgs) -> anyhow::Result<()> {
    let (dir, run, resume) = match &args.resume {
        Some(dir) => (dir.clone(), resumed_run(dir, args.episodes)?, true),
        None => {
            let dir = args.out.clone().context("--out is required")?;
            let run = new_run(args)?;
            start_run(&dir, &run)?;
            (dir, run, false)
        }
    };
    let started = Instant::now();
    let threads = super::threads_or_all(args.threads);
    let cancel = super::cancel_on_ctrl_c()?;
    let display = Display {
        bar: !args.quiet,
        label: String::new(),
    };
    let outcome = train_run(&dir, &run, resume, threads, &display, &cancel)?;
    eprintln!(
        "{} after {} episodes, {} env steps, {:.0} s; checkpoints in {}",
        if outcome.cancelled { "stopped" } else { "done" },
        outcome.episodes_done,
        outcome.global_step,
        started.elapsed().as_secs_f64(),
        kerb_agent::run::train::checkpoint_dir(&dir).display()
    );
    if let Some(policy) = &outcome.policy {
        eprintln!("{}", policy_line(policy, &dir));
    }
    Ok(())
}

/// Where a finished run's policy is and what it plays.
pub(super) fn policy_line(policy: &Policy, dir: &Path) -> String {
    let members: Vec<String> = policy
        .members
        .iter()
        .map(|m| match m.validation_mean {
            Some(mean) => format!("{} ({mean:.1})", m.checkpoint),
            None => m.checkpoint.clone(),
        })
        .collect();
    format!(
        "policy {}: {}; play it with kerb eval --policy {}",
        policy.rule,
        members.join(", "),
        dir.display()
    )
}

/// Creates run directory `dir` for a new run and records the run in it (`run.json`); a
/// directory that already holds a run is refused.
pub(super) fn start_run(dir: &Path, run: &RunFile) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("Failed to create {}", dir.display()))?;
    if latest_checkpoint(dir).exists() {
        bail!(
            "{} already holds a run; use --resume {0} to continue it",
            dir.display()
        );
    }
    std::fs::write(dir.join(RUN_FILE), serde_json::to_vec_pretty(run)?)
        .context("Failed to write run.json")
}

/// How a training run shows its progress.
pub(super) struct Display {
    /// A progress bar (else only the evaluations, one line each).
    pub(super) bar: bool,
    /// Put before each line, to tell runs that share a terminal apart.
    pub(super) label: String,
}

/// Trains the run of directory `dir` (new, or continued from its latest checkpoint when
/// `resume`), writing `episodes.csv` and `training_evaluations.csv` as it goes.
pub(super) fn train_run(
    dir: &Path,
    run: &RunFile,
    resume: bool,
    threads: usize,
    display: &Display,
    cancel: &CancelToken,
) -> anyhow::Result<TrainOutcome> {
    let request = TrainRequest {
        hyperparameters: run.hyperparameters.clone(),
        seed: run.seed,
        out_dir: dir.to_path_buf(),
        resume,
        threads,
    };
    let episodes = run.hyperparameters.run.episodes;
    // Episode rows are numbered from 0, evaluation rows by the episodes done before them.
    let covered = completed_episodes(dir)?;
    let mut csv = CsvLog::open(&dir.join(EPISODES_CSV), resume, |r: &EpisodeRecord| {
        r.episode < covered
    })?;
    let mut evaluations = CsvLog::open(
        &dir.join(EVALUATIONS_CSV),
        resume,
        |r: &EvaluationCsvRow| r.episode <= covered,
    )?;
    let bar = progress_bar(episodes, !display.bar);
    let mut observer = |event: &RunEvent| -> anyhow::Result<()> {
        match event {
            RunEvent::Episode(e) => {
                csv.write(e)?;
                bar.set_position(e.episode + 1);
                bar.set_message(format!(
                    "return {:8.1}  ε {:.3}  {:6.0} steps/s",
                    e.episodic_return,
                    e.exploration_rate,
                    e.steps as f64 / e.wall_time_s.max(1e-9)
                ));
            }
            RunEvent::Evaluation(ev) => {
                evaluations.write(&EvaluationCsvRow::from(ev))?;
                let line = format!(
                    "{}evaluation after {} episodes ({}): mean {:.1} ± {:.1} over {}",
                    display.label,
                    ev.episode,
                    ev.rules,
                    ev.summary.mean,
                    ev.summary.std,
                    ev.summary.count
                );
                if bar.is_hidden() {
                    eprintln!("{line}");
                } else {
                    bar.println(line);
                }
            }
            RunEvent::Checkpoint(_) => {}
        }
        Ok(())
    };
    let outcome = kerb_agent::run::train(&request, &mut observer, cancel)?;
    bar.finish_and_clear();
    Ok(outcome)
}

fn new_run(args: &TrainArgs) -> anyhow::Result<RunFile> {
    let mut overrides = parse_sets(&args.set)?;
    if let Some(episodes) = args.episodes {
        overrides.insert("episodes".into(), Value::from(episodes));
    }
    let hyperparameters = args.preset.resolve(&overrides)?;
    Ok(RunFile {
        preset: args.preset,
        seed: args.seed,
        hyperparameters,
    })
}

/// The run file of `dir`, with its episode budget raised to `episodes` if given (so a finished
/// run can be extended).
fn resumed_run(dir: &Path, episodes: Option<u64>) -> anyhow::Result<RunFile> {
    let mut run = read_run_file(dir)?;
    if let Some(episodes) = episodes {
        let mut overrides = Map::new();
        overrides.insert("episodes".into(), Value::from(episodes));
        run.hyperparameters = run.hyperparameters.with_overrides(&overrides)?;
        std::fs::write(dir.join(RUN_FILE), serde_json::to_vec_pretty(&run)?)
            .context("Failed to update run.json")?;
    }
    Ok(run)
}

/// The run file of run directory `dir`.
pub(super) fn read_run_file(dir: &Path) -> anyhow::Result<RunFile> {
    let path = dir.join(RUN_FILE);
    let bytes =
        std::fs::read(&path).with_context(|| format!("Failed to read {}", path.display()))?;
    serde_json::from_slice(&bytes)
        .with_context(|| format!("{} is not a kerb run file", path.display()))
}

/// `key=value` pairs; the value is JSON if it parses as JSON, else a string.
fn parse_sets(sets: &[String]) -> anyhow::Result<Map<String, Value>> {
    let mut map = Map::new();
    for set in sets {
        let (key, raw) = set
            .split_once('=')
            .with_context(|| format!("--set {set}: expected KEY=VALUE"))?;
        let value = serde_json::from_str(raw).unwrap_or_else(|_| Value::String(raw.to_string()));
        map.insert(key.trim().to_string(), value);
    }
    Ok(map)
}

fn progress_bar(len: u64, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} episodes  {msg}")
            .expect("the template is valid")
            .progress_chars("=> "),
    );
    bar
}

/// A CSV file with one row per run event, appended as they come. On resume it first drops the
/// rows the checkpoint does not cover: written after the boundary the run continues from (a
/// kill can also leave the last of them torn), so about to be written again.
struct CsvLog {
    writer: csv::Writer<File>,
}

impl CsvLog {
    /// Starts `path` afresh, or on resume keeps the rows that `covered` accepts.
    fn open<T: Serialize + DeserializeOwned>(
        path: &Path,
        resume: bool,
        covered: impl Fn(&T) -> bool,
    ) -> anyhow::Result<Self> {
        let exists = resume && path.exists();
        if exists {
            keep_rows(path, covered)?;
        }
        let file = OpenOptions::new()
            .create(true)
            .append(exists)
            .write(true)
            .truncate(!exists)
            .open(path)
            .with_context(|| format!("Failed to open {}", path.display()))?;
        Ok(CsvLog {
            writer: csv::WriterBuilder::new()
                .has_headers(!exists)
                .from_writer(file),
        })
    }

    fn write(&mut self, row: &impl Serialize) -> anyhow::Result<()> {
        self.writer.serialize(row)?;
        self.writer.flush()?;
        Ok(())
    }
}

/// Rewrites `path` (through a temporary file and a rename, so a kill now loses nothing) with
/// the rows before the first unreadable one that `covered` accepts.
fn keep_rows<T: Serialize + DeserializeOwned>(
    path: &Path,
    covered: impl Fn(&T) -> bool,
) -> anyhow::Result<()> {
    let mut reader = csv::Reader::from_path(path)
        .with_context(|| format!("Failed to read {}", path.display()))?;
    let kept: Vec<T> = reader
        .deserialize()
        .map_while(Result::ok)
        .filter(|row| covered(row))
        .collect();
    let tmp = path.with_extension("csv.tmp");
    let mut writer = csv::Writer::from_path(&tmp)
        .with_context(|| format!("Failed to create {}", tmp.display()))?;
    for row in &kept {
        writer.serialize(row)?;
    }
    writer.flush()?;
    drop(writer);
    std::fs::rename(&tmp, path).with_context(|| format!("Failed to replace {}", path.display()))
}

/// One row of `training_evaluations.csv`.
#[derive(Serialize, Deserialize)]
pub(super) struct EvaluationCsvRow {
    /// Training episodes done when it ran.
    pub(super) episode: u64,
    rules: EpisodeRules,
    count: u64,
    /// Mean return.
    pub(super) mean: f64,
    /// Standard deviation of the returns.
    pub(super) std: f64,
    min: f64,
    max: f64,
}

impl From<&EvaluationRecord> for EvaluationCsvRow {
    fn from(ev: &EvaluationRecord) -> Self {
        let s = &ev.summary;
        EvaluationCsvRow {
            episode: ev.episode,
            rules: ev.rules,
            count: s.count,
            mean: s.mean,
            std: s.std,
            min: s.min,
            max: s.max,
        }
    }
}
