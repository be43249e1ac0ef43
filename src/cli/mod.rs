//! The command line: `kerb [serve]`, `kerb worker`, `kerb env …`, `kerb train`, `kerb eval`,
//! `kerb experiment …`, `kerb plot`.

mod env_cmd;
mod env_render;
mod eval_cmd;
mod experiment_cmd;
mod plot_cmd;
mod train_cmd;

use anyhow::Context;
use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{Args, Parser, Subcommand};
use kerb_agent::run::CancelToken;
use kerb_agent::run::eval::TrackSet;
use kerb_agent::run::presets::MAX_ACTION_REPEAT;
use kerb_agent::run::{EpisodeRules, Preset};
use std::path::PathBuf;
use std::str::FromStr;

/// kerb: train and evaluate Double DQN agents on a fast Rust CarRacing.
#[derive(Debug, Parser)]
#[command(name = "kerb", version, about)]
pub(crate) struct Cli {
    /// What to do; without a subcommand kerb starts the service.
    #[command(subcommand)]
    pub command: Option<Command>,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub(crate) enum Command {
    /// Run the HTTP training service (the default).
    Serve(kerb_service::config::ServiceConfig),
    /// Run jobs from a shared database, without the API (a health endpoint only).
    Worker(kerb_service::config::WorkerConfig),
    /// Work with the environment on its own.
    #[command(subcommand)]
    Env(EnvCommand),
    /// Train an agent.
    Train(TrainArgs),
    /// Evaluate a checkpoint, an ensemble, or a finished run's policy.
    Eval(EvalArgs),
    /// Run experiments: arms × seeds, each run's policy evaluated, the arms compared.
    #[command(subcommand)]
    Experiment(ExperimentCommand),
    /// Draw a run's learning curve (PNG, or SVG for an `.svg` path) from its `episodes.csv`.
    Plot(PlotArgs),
}

/// `kerb env …` subcommands.
#[derive(Debug, Subcommand)]
pub(crate) enum EnvCommand {
    /// Print `seed,tiles,curbs,length` CSV for a range of track seeds.
    Tracks(TracksArgs),
    /// Measure steps per second (observation rendered every step) and reset time.
    Bench(EnvBenchArgs),
    /// Drive a simple policy and write the frame after N steps (PNG) or the episode (GIF).
    Render(RenderArgs),
}

/// Arguments of `kerb env tracks`.
#[derive(Debug, Args)]
pub(crate) struct TracksArgs {
    /// Seed range, `A..B` (B excluded) or a single seed.
    #[arg(long, default_value = "0..10")]
    pub seeds: String,
}

/// Arguments of `kerb env bench`.
#[derive(Debug, Args)]
pub(crate) struct EnvBenchArgs {
    /// Steps to time.
    #[arg(long, default_value_t = 20_000)]
    pub steps: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// A scripted policy for `kerb env render`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum RenderPolicy {
    /// No controls.
    Noop,
    /// Uniformly random paper actions (seeded).
    Random,
    /// Full gas straight ahead.
    Straight,
}

/// Arguments of `kerb env render`.
#[derive(Debug, Args)]
pub(crate) struct RenderArgs {
    /// Track seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Steps to take before the frame is written.
    #[arg(long, default_value_t = 60)]
    pub steps: u64,
    /// Policy to drive with.
    #[arg(long, value_enum, default_value_t = RenderPolicy::Noop)]
    pub policy: RenderPolicy,
    /// Nearest-neighbour upscale factor of the written 96×96 frame.
    #[arg(long, default_value_t = 1)]
    pub scale: u32,
    /// Write the final observation here (PNG).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write the whole episode as an animated GIF here.
    #[arg(long)]
    pub gif: Option<PathBuf>,
    /// Render the 600×400 video frame instead of the 96×96 observation.
    #[arg(long)]
    pub video: bool,
}

/// Arguments of `kerb train`.
#[derive(Debug, Args)]
pub(crate) struct TrainArgs {
    /// Starting hyperparameter set.
    #[arg(long, default_value_t, value_parser = named::<Preset>())]
    pub preset: Preset,
    /// Training episodes (overrides the preset).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Run seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Override one hyperparameter, `key=value` (value parsed as JSON, else a string).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Output directory (episodes.csv, checkpoints).
    #[arg(long, required_unless_present = "resume")]
    pub out: Option<PathBuf>,
    /// Continue a stopped run in this directory.
    #[arg(long, conflicts_with = "out")]
    pub resume: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Threads for the update's batch shards and the evaluations (default: every core). Only
    /// the speed depends on it: the run's records and checkpoints are the same for any number.
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=256))]
    pub threads: Option<u16>,
}

/// Arguments of `kerb eval`.
#[derive(Debug, Args)]
pub(crate) struct EvalArgs {
    /// Checkpoint file (safetensors).
    #[arg(long, required_unless_present = "policy")]
    pub checkpoint: Option<PathBuf>,
    /// Another checkpoint played as an ensemble with `--checkpoint`: greedy on the mean of
    /// their Q-values (repeatable; each must preprocess and stack frames as `--checkpoint`
    /// does; the run settings are `--checkpoint`'s).
    #[arg(long, value_name = "CHECKPOINT", conflicts_with = "policy")]
    pub ensemble: Vec<PathBuf>,
    /// A finished run's directory: play the policy it recorded (`policy.json`: its rule's
    /// checkpoints, as an ensemble when there are several).
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "checkpoint")]
    pub policy: Option<PathBuf>,
    /// Named tracks: `test` (100 from 1,000,000), `validation` (200 from 2,000,000) or
    /// `heldout` (200 from 2,000,300); `--episodes` plays fewer or more of them.
    #[arg(long, value_parser = listed::<TrackSet>(TrackSet::ALL.map(TrackSet::name)), conflicts_with = "seed")]
    pub tracks: Option<TrackSet>,
    /// Episodes to run (default: the `--tracks` set's count, else 10).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Track seed of the first episode (default: the `--tracks` set's first, else the test
    /// tracks' first, 1,000,000).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Episode rules (an evaluation's: `seed-test` or `standard`).
    #[arg(long, default_value_t = EpisodeRules::Standard, value_parser = evaluation_rules())]
    pub rules: EpisodeRules,
    /// Env frames per decision under `standard` rules (default: the checkpoint's
    /// `eval_action_repeat`, else its training `action_repeat`).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=MAX_ACTION_REPEAT as i64))]
    pub action_repeat: Option<u8>,
    /// Per-episode CSV output.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Record the first episode as an animated GIF.
    #[arg(long)]
    pub gif: Option<PathBuf>,
    /// Episodes played at once (default: every core); the results are the same for any number.
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=256))]
    pub threads: Option<u16>,
    /// Play Gymnasium's domain-randomised colours (drawn at each episode's reset, before its
    /// track, so the tracks are other than the plain seeds').
    #[arg(long)]
    pub domain_randomize: bool,
}

/// `kerb experiment …` subcommands.
#[derive(Debug, Subcommand)]
pub(crate) enum ExperimentCommand {
    /// Run (or resume) an experiment from its spec, on this machine.
    Run(ExperimentRunArgs),
    /// Print an experiment directory's report (Markdown) and rewrite its summary files.
    Report(ExperimentReportArgs),
}

/// Arguments of `kerb experiment run`.
#[derive(Debug, Args)]
pub(crate) struct ExperimentRunArgs {
    /// The spec (TOML, or JSON for a `.json` name).
    pub spec: PathBuf,
    /// The experiment's directory: its frozen spec, every run, the summary and the report.
    /// Running again on the same directory resumes it; another spec there is refused.
    #[arg(long)]
    pub out: PathBuf,
    /// Runs trained at once.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub parallel: u16,
    /// Threads of each run (default: the cores shared among the parallel runs). Only the speed
    /// depends on it.
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=256))]
    pub threads: Option<u16>,
}

/// Arguments of `kerb experiment report`.
#[derive(Debug, Args)]
pub(crate) struct ExperimentReportArgs {
    /// The experiment's directory (`kerb experiment run --out`).
    pub dir: PathBuf,
}

/// Ctrl-C or SIGTERM sets the token: a run stops at its next step and keeps its last episode
/// boundary (more signals change nothing; a SIGKILL would lose nothing more either).
fn cancel_on_ctrl_c() -> anyhow::Result<CancelToken> {
    let cancel = CancelToken::new();
    let handle = cancel.clone();
    match ctrlc::set_handler(move || handle.cancel()) {
        // A process that already installed one (a test calling twice) keeps the first.
        Ok(()) | Err(ctrlc::Error::MultipleHandlers) => Ok(cancel),
        Err(e) => Err(e).context("Failed to install the Ctrl-C handler"),
    }
}

/// `--threads`, or every core the process may use.
pub(crate) fn threads_or_all(threads: Option<u16>) -> usize {
    threads.map_or_else(kerb_agent::process::available_cores, usize::from)
}

/// Arguments of `kerb plot`.
#[derive(Debug, Args)]
pub(crate) struct PlotArgs {
    /// Run directory written by `kerb train` (its `episodes.csv` is read).
    #[arg(long)]
    pub run: PathBuf,
    /// Where to write the picture: SVG when the name ends in `.svg`, PNG otherwise.
    #[arg(long)]
    pub out: PathBuf,
    /// An evaluation's per-episode CSV (`kerb eval --out`), as `EPISODE=FILE`, or `FILE` whose
    /// name ends in the training episode of its checkpoint (`eval_800.csv`). Repeatable; drawn
    /// as one series, beside the run's own in-training evaluations (`training_evaluations.csv`,
    /// when the run has one).
    #[arg(long = "eval-csv", value_name = "[EPISODE=]FILE")]
    pub eval_csv: Vec<String>,
    /// Legend text of the `--eval-csv` series.
    #[arg(long, default_value = "evaluation mean ± std")]
    pub eval_label: String,
    /// Draw a horizontal reference line at this return (the paper's human baseline is 829).
    #[arg(long)]
    pub reference: Option<f64>,
    /// Label of the reference line.
    #[arg(long, default_value = "human baseline")]
    pub reference_label: String,
    /// Episodes in the moving average.
    #[arg(long, default_value_t = kerb_plot::DEFAULT_WINDOW)]
    pub window: usize,
    /// Title (default: the run directory's name).
    #[arg(long)]
    pub title: Option<String>,
}

/// Runs the parsed command line.
pub(crate) fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        None => kerb_service::serve(kerb_service::config::ServiceConfig::from_env_and_defaults()),
        Some(Command::Serve(config)) => kerb_service::serve(config),
        Some(Command::Worker(config)) => kerb_service::work(config),
        Some(Command::Env(EnvCommand::Tracks(args))) => env_cmd::tracks(&args),
        Some(Command::Env(EnvCommand::Bench(args))) => env_cmd::bench(&args),
        Some(Command::Env(EnvCommand::Render(args))) => env_render::render(&args),
        Some(Command::Train(args)) => train_cmd::train(&args),
        Some(Command::Eval(args)) => eval_cmd::eval(&args),
        Some(Command::Experiment(ExperimentCommand::Run(args))) => experiment_cmd::run(&args),
        Some(Command::Experiment(ExperimentCommand::Report(args))) => experiment_cmd::report(&args),
        Some(Command::Plot(args)) => plot_cmd::plot(&args),
    }
}

/// A parser for an enum whose names `strum` defines: `--help` lists them, and clap refuses any
/// other before the value is parsed.
fn named<T>() -> impl TypedValueParser<Value = T>
where
    T: FromStr + strum::VariantNames + Clone + Send + Sync + 'static,
{
    listed(T::VARIANTS.iter().copied())
}

/// A parser for the rule sets an evaluation may use ([`EpisodeRules::EVALUATION`]).
fn evaluation_rules() -> impl TypedValueParser<Value = EpisodeRules> {
    listed(EpisodeRules::EVALUATION.map(EpisodeRules::name))
}

/// A parser that accepts exactly `names`, each of which parses as a `T`.
fn listed<T>(names: impl IntoIterator<Item = &'static str>) -> impl TypedValueParser<Value = T>
where
    T: FromStr + Clone + Send + Sync + 'static,
{
    PossibleValuesParser::new(names)
        .map(|name| T::from_str(&name).unwrap_or_else(|_| unreachable!("{name} is listed")))
}
