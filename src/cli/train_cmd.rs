//! `kerb train` and `kerb eval`: the runners with a progress bar and CSV files.

use super::{EvalArgs, TrainArgs};
use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use kerb_agent::run::events::EvaluationRecord;
use kerb_agent::run::train::{TrainRequest, completed_episodes, latest_checkpoint};
use kerb_agent::run::{
    CancelToken, EpisodeRecord, EpisodeRules, EvalRequest, Hyperparameters, Preset, ReturnSummary,
    RunEvent,
};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::fs::{File, OpenOptions};
use std::path::Path;
use std::time::Instant;

/// What `kerb train` records about a run so `--resume` can continue it.
#[derive(Debug, Serialize, Deserialize)]
struct RunFile {
    preset: Preset,
    seed: u64,
    hyperparameters: Hyperparameters,
}

const RUN_FILE: &str = "run.json";
const EPISODES_CSV: &str = "episodes.csv";
/// The in-training evaluations of a run directory, one row per evaluation (`kerb plot` reads it).
pub(super) const EVALUATIONS_CSV: &str = "training_evaluations.csv";

/// Trains from the command line.
pub fn train(args: &TrainArgs) -> anyhow::Result<()> {
    let (dir, run, resume) = match &args.resume {
        Some(dir) => (dir.clone(), resumed_run(dir, args.episodes)?, true),
        None => {
            let dir = args.out.clone().context("--out is required")?;
            let run = new_run(args)?;
            std::fs::create_dir_all(&dir)
                .with_context(|| format!("Failed to create {}", dir.display()))?;
            if latest_checkpoint(&dir).exists() {
                bail!(
                    "{} already holds a run; use --resume {0} to continue it",
                    dir.display()
                );
            }
            std::fs::write(dir.join(RUN_FILE), serde_json::to_vec_pretty(&run)?)
                .context("Failed to write run.json")?;
            (dir, run, false)
        }
    };
    let request = TrainRequest {
        hyperparameters: run.hyperparameters.clone(),
        seed: run.seed,
        out_dir: dir.clone(),
        resume,
        threads: super::threads_or_all(args.threads),
    };
    let episodes = run.hyperparameters.run.episodes;
    // Episode rows are numbered from 0, evaluation rows by the episodes done before them.
    let covered = completed_episodes(&dir)?;
    let mut csv = CsvLog::open(&dir.join(EPISODES_CSV), resume, |r: &EpisodeRecord| {
        r.episode < covered
    })?;
    let mut evaluations = CsvLog::open(
        &dir.join(EVALUATIONS_CSV),
        resume,
        |r: &EvaluationCsvRow| r.episode <= covered,
    )?;
    let bar = progress_bar(episodes, args.quiet);
    let started = Instant::now();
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
                    "evaluation after {} episodes ({}): mean {:.1} ± {:.1} over {}",
                    ev.episode, ev.rules, ev.summary.mean, ev.summary.std, ev.summary.count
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
    let cancel = cancel_on_ctrl_c()?;
    let outcome = kerb_agent::run::train(&request, &mut observer, &cancel)?;
    bar.finish_and_clear();
    eprintln!(
        "{} after {} episodes, {} env steps, {:.0} s; checkpoints in {}",
        if outcome.cancelled { "stopped" } else { "done" },
        outcome.episodes_done,
        outcome.global_step,
        started.elapsed().as_secs_f64(),
        kerb_agent::run::train::checkpoint_dir(&dir).display()
    );
    Ok(())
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

fn read_run_file(dir: &Path) -> anyhow::Result<RunFile> {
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

/// Ctrl-C or SIGTERM sets the token: the run stops at its next step and keeps its last
/// episode boundary (more signals change nothing; a SIGKILL would lose nothing more either).
fn cancel_on_ctrl_c() -> anyhow::Result<CancelToken> {
    let cancel = CancelToken::new();
    let handle = cancel.clone();
    match ctrlc::set_handler(move || handle.cancel()) {
        // A process that already installed one (a test calling twice) keeps the first.
        Ok(()) | Err(ctrlc::Error::MultipleHandlers) => Ok(cancel),
        Err(e) => Err(e).context("Failed to install the Ctrl-C handler"),
    }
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

/// Evaluates from the command line.
pub fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    let rules = args.rules;
    let request = EvalRequest {
        checkpoint: args.checkpoint.clone(),
        ensemble: args.ensemble.clone(),
        episodes: args.episodes,
        seed: args.seed,
        rules,
        action_repeat: args.action_repeat.map(usize::from),
        max_episode_steps: None,
        record_gif: args.gif.clone(),
        threads: super::threads_or_all(args.threads),
    };
    let mut writer = args
        .out
        .as_ref()
        .map(|p| {
            csv::Writer::from_path(p).with_context(|| format!("Failed to create {}", p.display()))
        })
        .transpose()?;
    let mut observer = |event: &RunEvent| -> anyhow::Result<()> {
        if let RunEvent::Episode(e) = event {
            eprintln!(
                "episode {:3}  seed {}  return {:8.2}  tiles {}/{}  steps {}  ({})",
                e.episode,
                e.seed,
                e.episodic_return,
                e.tiles_visited,
                e.total_tiles,
                e.steps,
                e.end_reason
            );
            if let Some(w) = writer.as_mut() {
                w.serialize(e)?;
                w.flush()?;
            }
        }
        Ok(())
    };
    let outcome = kerb_agent::run::evaluate(&request, &mut observer, &cancel_on_ctrl_c()?)?;
    match outcome.summary {
        Some(s) => print_summary(&s, rules, args, outcome.trained_episodes),
        None => eprintln!("no episode finished"),
    }
    Ok(())
}

/// One JSON line: the paper's test statistics, and which checkpoint (and ensemble members,
/// when there are any) they belong to.
fn print_summary(s: &ReturnSummary, rules: EpisodeRules, args: &EvalArgs, trained: Option<u64>) {
    let shown = |p: &std::path::PathBuf| p.display().to_string();
    println!(
        "{}",
        serde_json::json!({
            "checkpoint": shown(&args.checkpoint),
            "ensemble": args.ensemble.iter().map(shown).collect::<Vec<_>>(),
            "trained_episodes": trained,
            "rules": rules.name(),
            "episodes": s.count,
            "max": s.max,
            "min": s.min,
            "mean": s.mean,
            "std": s.std,
            "variance": s.variance,
        })
    );
}
