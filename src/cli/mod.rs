//! The command line: `kerb [serve]`, `kerb worker`, `kerb env …`, `kerb train`, `kerb eval`, `kerb plot`.

mod env_cmd;
mod env_render;
mod plot_cmd;
mod train_cmd;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{Args, Parser, Subcommand};
use kerb_agent::run::eval::{DEFAULT_EVAL_EPISODES, TEST_TRACK_SEED};
use kerb_agent::run::presets::MAX_ACTION_REPEAT;
use kerb_agent::run::{EpisodeRules, Preset};
use std::path::PathBuf;
use std::str::FromStr;

/// kerb: train and evaluate Double DQN agents on a fast Rust CarRacing.
#[derive(Debug, Parser)]
#[command(name = "kerb", version, about)]
pub struct Cli {
    /// What to do; without a subcommand kerb starts the service.
    #[command(subcommand)]
    pub command: Option<Command>,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the HTTP training service (the default).
    Serve(kerb_service::config::ServiceConfig),
    /// Run jobs from a shared database, without the API (a health endpoint only).
    Worker(kerb_service::config::WorkerConfig),
    /// Work with the environment on its own.
    #[command(subcommand)]
    Env(EnvCommand),
    /// Train an agent.
    Train(TrainArgs),
    /// Evaluate a checkpoint.
    Eval(EvalArgs),
    /// Draw a run's learning curve (PNG, or SVG for an `.svg` path) from its `episodes.csv`.
    Plot(PlotArgs),
}

/// `kerb env …` subcommands.
#[derive(Debug, Subcommand)]
pub enum EnvCommand {
    /// Print `seed,tiles,curbs,length` CSV for a range of track seeds.
    Tracks(TracksArgs),
    /// Measure steps per second (observation rendered every step) and reset time.
    Bench(EnvBenchArgs),
    /// Drive a simple policy and write the frame after N steps (PNG) or the episode (GIF).
    Render(RenderArgs),
}

/// Arguments of `kerb env tracks`.
#[derive(Debug, Args)]
pub struct TracksArgs {
    /// Seed range, `A..B` (B excluded) or a single seed.
    #[arg(long, default_value = "0..10")]
    pub seeds: String,
}

/// Arguments of `kerb env bench`.
#[derive(Debug, Args)]
pub struct EnvBenchArgs {
    /// Steps to time.
    #[arg(long, default_value_t = 20_000)]
    pub steps: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// A scripted policy for `kerb env render`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RenderPolicy {
    /// No controls.
    Noop,
    /// Uniformly random paper actions (seeded).
    Random,
    /// Full gas straight ahead.
    Straight,
}

/// Arguments of `kerb env render`.
#[derive(Debug, Args)]
pub struct RenderArgs {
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
pub struct TrainArgs {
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
pub struct EvalArgs {
    /// Checkpoint file (safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Another checkpoint played as an ensemble with `--checkpoint`: greedy on the mean of
    /// their Q-values (repeatable; each must preprocess and stack frames as `--checkpoint`
    /// does; the run settings are `--checkpoint`'s).
    #[arg(long, value_name = "CHECKPOINT")]
    pub ensemble: Vec<PathBuf>,
    /// Episodes to run.
    #[arg(long, default_value_t = DEFAULT_EVAL_EPISODES)]
    pub episodes: u64,
    /// Track seed of the first episode (the test tracks start here).
    #[arg(long, default_value_t = TEST_TRACK_SEED)]
    pub seed: u64,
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
}

/// `--threads`, or every core the process may use.
pub fn threads_or_all(threads: Option<u16>) -> usize {
    threads.map_or_else(kerb_agent::process::available_cores, usize::from)
}

/// Arguments of `kerb plot`.
#[derive(Debug, Args)]
pub struct PlotArgs {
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
    #[arg(long, default_value_t = kerb_service::plot::DEFAULT_WINDOW)]
    pub window: usize,
    /// Title (default: the run directory's name).
    #[arg(long)]
    pub title: Option<String>,
}

/// Runs the parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        None => kerb_service::serve(kerb_service::config::ServiceConfig::from_env_and_defaults()),
        Some(Command::Serve(config)) => kerb_service::serve(config),
        Some(Command::Worker(config)) => kerb_service::work(config),
        Some(Command::Env(EnvCommand::Tracks(args))) => env_cmd::tracks(&args),
        Some(Command::Env(EnvCommand::Bench(args))) => env_cmd::bench(&args),
        Some(Command::Env(EnvCommand::Render(args))) => env_render::render(&args),
        Some(Command::Train(args)) => train_cmd::train(&args),
        Some(Command::Eval(args)) => train_cmd::eval(&args),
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
