//! An experiment's results and their statistics: per run, its policy's scores on each track
//! set; per arm, the mean over seeds with its standard error and bootstrap interval and the
//! interquartile mean of every episode; per pair of arms, the paired differences on the same
//! seeds and tracks; and the verdict of the decision written down in the spec.

use super::spec::{Decision, DecisionStatistic, ExperimentSpec};
use super::stats::{self, Interval};
use crate::run::eval::TrackSet;
use crate::run::{EndReason, EpisodeRecord, Policy, Preset, ReturnSummary};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::collections::BTreeMap;
use strum::{Display, IntoStaticStr};

/// How an evaluation episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Display, IntoStaticStr)]
#[strum(serialize_all = "kebab-case")]
pub enum Ending {
    /// The env ended it with at least 95 % of the tiles visited: the lap.
    Finished,
    /// The step limit.
    Limit,
    /// Anything else: the car left the playfield, or the rules stopped it early.
    Lost,
}

/// The share of tiles an episode ended by the env must have visited to count as finished.
const FINISHED_TILE_SHARE: f64 = 0.95;

impl Ending {
    /// How `record` ended.
    pub fn of(record: &EpisodeRecord) -> Ending {
        let share = record.tiles_visited as f64 / record.total_tiles.max(1) as f64;
        match record.end_reason.parse() {
            Ok(EndReason::Truncated) => Ending::Limit,
            Ok(EndReason::Terminated) if share >= FINISHED_TILE_SHARE => Ending::Finished,
            _ => Ending::Lost,
        }
    }
}

/// What a finished run of an experiment is, apart from its scores: its seed, the policy it
/// plays, and what it cost.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunFacts {
    /// The run seed.
    pub seed: u64,
    /// The arm whose run this arm's policy was chosen from, when the two train alike (and
    /// differ only in their policy rule); none for a run of its own.
    pub trained_by: Option<String>,
    /// What the run plays.
    pub policy: Policy,
    /// Training episodes.
    pub episodes_trained: u64,
    /// Agent decisions in training.
    pub decisions: u64,
    /// Wall time of this arm's work on the seed (training, when the run is its own, and
    /// evaluation), seconds.
    pub wall_s: f64,
}

/// What one finished run of an experiment brought: the run, and its policy's evaluation
/// episodes on each track set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    /// The arm.
    pub arm: String,
    /// The run.
    #[serde(flatten)]
    pub run: RunFacts,
    /// The policy's evaluation episodes, per track set, in track order.
    pub evaluations: BTreeMap<TrackSet, Vec<EpisodeRecord>>,
}

/// Settings of every statistic in a summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StatisticsSettings {
    /// Confidence of the intervals.
    pub confidence: f64,
    /// Bootstrap resamples.
    pub resamples: usize,
    /// Seed of the bootstrap generator (NumPy's `default_rng`).
    pub bootstrap_seed: u64,
}

/// The summary of an experiment, `summary.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExperimentSummary {
    /// The experiment's name.
    pub name: String,
    /// Runs finished, and runs in the spec.
    pub runs_done: usize,
    /// Runs in the spec.
    pub runs_total: usize,
    /// How the statistics were computed.
    pub statistics: StatisticsSettings,
    /// Per arm, in the spec's order.
    pub arms: Vec<ArmSummary>,
    /// Every other arm against the first, and the decision's pair (once, as adopt − over).
    pub comparisons: Vec<Comparison>,
    /// The decision's verdict, once both of its arms have every seed.
    pub verdict: Option<Verdict>,
}

/// One arm's runs and their statistics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArmSummary {
    /// Name.
    pub name: String,
    /// Preset.
    pub preset: Preset,
    /// Overrides.
    pub set: Map<String, Value>,
    /// Finished runs, in the spec's seed order.
    pub runs: Vec<RunSummary>,
    /// Statistics over the runs, per track set.
    pub tracks: Vec<ArmTracks>,
}

/// One run's policy and scores.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// The run.
    #[serde(flatten)]
    pub run: RunFacts,
    /// Scores per track set.
    pub tracks: Vec<RunTracks>,
}

/// A run's policy on one track set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunTracks {
    /// The set.
    pub set: TrackSet,
    /// Max, min, mean and population std of the returns.
    #[serde(flatten)]
    pub returns: ReturnSummary,
    /// Episodes that finished the lap.
    pub finished: u64,
    /// Episodes cut at the step limit.
    pub limit: u64,
    /// Episodes lost.
    pub lost: u64,
}

/// An arm's statistics on one track set, over its runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArmTracks {
    /// The set.
    pub set: TrackSet,
    /// Runs counted.
    pub seeds: usize,
    /// Mean over runs of each run's mean.
    pub mean: f64,
    /// Its standard error (none for one run).
    pub standard_error: Option<f64>,
    /// Its bootstrap interval over seeds (none for one run).
    pub interval: Option<Interval>,
    /// Interquartile mean of every episode of every run.
    pub interquartile_mean: f64,
    /// The lowest run mean.
    pub lowest_run: f64,
    /// The lowest episode.
    pub lowest_episode: f64,
}

/// Arm `arm` against arm `baseline`, episode by episode on the seeds both have run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    /// The arm compared.
    pub arm: String,
    /// The arm it is compared with.
    pub baseline: String,
    /// Per track set.
    pub tracks: Vec<PairedTracks>,
}

/// Paired differences (arm − baseline) on one track set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairedTracks {
    /// The set.
    pub set: TrackSet,
    /// Seeds paired.
    pub seeds: Vec<u64>,
    /// Episodes paired.
    pub pairs: usize,
    /// Mean difference over every pair.
    pub mean_difference: f64,
    /// Its hierarchical bootstrap interval (seeds, then tracks; none for one seed).
    pub interval: Option<Interval>,
    /// Probability that the arm beats the baseline on a random seed and track (ties half).
    pub probability_of_improvement: f64,
    /// Mean difference of each seed, in `seeds` order.
    pub per_seed: Vec<f64>,
}

/// The decision's outcome.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// The decision as written.
    #[serde(flatten)]
    pub decision: Decision,
    /// The statistic's value.
    pub value: Option<f64>,
    /// Whether `adopt` is adopted: the value is above the threshold.
    pub adopted: bool,
}

/// The summary of what has finished of `spec`'s runs (`results`, any order).
pub fn summarize(spec: &ExperimentSpec, results: &[RunResult]) -> ExperimentSummary {
    let arms: Vec<ArmSummary> = spec
        .arms
        .iter()
        .map(|arm| {
            let runs: Vec<&RunResult> = spec
                .all_seeds()
                .iter()
                .filter_map(|seed| {
                    results
                        .iter()
                        .find(|r| r.arm == arm.name && r.run.seed == *seed)
                })
                .collect();
            ArmSummary {
                name: arm.name.clone(),
                preset: arm.preset,
                set: arm.set.clone(),
                runs: runs.iter().map(|r| run_summary(spec, r)).collect(),
                tracks: spec
                    .evaluation
                    .tracks
                    .iter()
                    .filter_map(|t| arm_tracks(t.set, &runs))
                    .collect(),
            }
        })
        .collect();
    let mut pairs: Vec<(&str, &str)> = spec.arms[1..]
        .iter()
        .map(|a| (a.name.as_str(), spec.arms[0].name.as_str()))
        .collect();
    // The decision's pair once, the way the decision reads it (adopt − over).
    if let Some(d) = &spec.decision {
        let decided = (d.adopt.as_str(), d.over.as_str());
        pairs.retain(|&(arm, baseline)| (baseline, arm) != decided);
        if !pairs.contains(&decided) {
            pairs.push(decided);
        }
    }
    let comparisons: Vec<Comparison> = pairs
        .into_iter()
        .map(|(arm, baseline)| compare(spec, results, arm, baseline))
        .collect();
    let verdict = spec
        .decision
        .as_ref()
        .and_then(|d| verdict(spec, d, &comparisons));
    ExperimentSummary {
        name: spec.name.clone(),
        runs_done: results.len(),
        runs_total: spec.arms.len() * spec.all_seeds().len(),
        statistics: StatisticsSettings {
            confidence: stats::CONFIDENCE,
            resamples: stats::RESAMPLES,
            bootstrap_seed: stats::BOOTSTRAP_SEED,
        },
        arms,
        comparisons,
        verdict,
    }
}

fn returns(records: &[EpisodeRecord]) -> Vec<f64> {
    records.iter().map(|r| r.episodic_return).collect()
}

fn run_summary(spec: &ExperimentSpec, result: &RunResult) -> RunSummary {
    let tracks = spec
        .evaluation
        .tracks
        .iter()
        .filter_map(|t| {
            let records = result.evaluations.get(&t.set)?;
            let count = |ending| records.iter().filter(|r| Ending::of(r) == ending).count() as u64;
            Some(RunTracks {
                set: t.set,
                returns: ReturnSummary::of(&returns(records))?,
                finished: count(Ending::Finished),
                limit: count(Ending::Limit),
                lost: count(Ending::Lost),
            })
        })
        .collect();
    RunSummary {
        run: result.run.clone(),
        tracks,
    }
}

fn arm_tracks(set: TrackSet, runs: &[&RunResult]) -> Option<ArmTracks> {
    let per_run: Vec<Vec<f64>> = runs
        .iter()
        .filter_map(|r| r.evaluations.get(&set))
        .map(|records| returns(records))
        .filter(|returns| !returns.is_empty())
        .collect();
    if per_run.is_empty() {
        return None;
    }
    let means: Vec<f64> = per_run.iter().map(|r| stats::mean(r)).collect();
    let every: Vec<f64> = per_run.iter().flatten().copied().collect();
    Some(ArmTracks {
        set,
        seeds: means.len(),
        mean: stats::mean(&means),
        standard_error: stats::standard_error(&means),
        interval: stats::bootstrap_mean_interval(&means),
        interquartile_mean: stats::interquartile_mean(&every),
        lowest_run: means.iter().copied().fold(f64::INFINITY, f64::min),
        lowest_episode: every.iter().copied().fold(f64::INFINITY, f64::min),
    })
}

fn compare(spec: &ExperimentSpec, results: &[RunResult], arm: &str, baseline: &str) -> Comparison {
    let find = |name: &str, seed: u64| results.iter().find(|r| r.arm == name && r.run.seed == seed);
    let tracks = spec
        .evaluation
        .tracks
        .iter()
        .filter_map(|t| {
            let mut seeds = Vec::new();
            let mut differences = Vec::new();
            for seed in spec.all_seeds() {
                let (Some(b), Some(a)) = (find(arm, seed), find(baseline, seed)) else {
                    continue;
                };
                let (Some(b), Some(a)) = (b.evaluations.get(&t.set), a.evaluations.get(&t.set))
                else {
                    continue;
                };
                // Pairs are the same track: both arms play a set from its first seed.
                let paired: Vec<f64> = b
                    .iter()
                    .zip(a)
                    .filter(|(b, a)| b.seed == a.seed)
                    .map(|(b, a)| b.episodic_return - a.episodic_return)
                    .collect();
                if !paired.is_empty() {
                    seeds.push(seed);
                    differences.push(paired);
                }
            }
            paired_tracks(t.set, seeds, &differences)
        })
        .collect();
    Comparison {
        arm: arm.to_string(),
        baseline: baseline.to_string(),
        tracks,
    }
}

fn paired_tracks(set: TrackSet, seeds: Vec<u64>, differences: &[Vec<f64>]) -> Option<PairedTracks> {
    if differences.is_empty() {
        return None;
    }
    let every: Vec<f64> = differences.iter().flatten().copied().collect();
    Some(PairedTracks {
        set,
        seeds,
        pairs: every.len(),
        mean_difference: stats::mean(&every),
        interval: stats::paired_bootstrap_interval(differences),
        probability_of_improvement: stats::probability_of_improvement(differences),
        per_seed: differences.iter().map(|d| stats::mean(d)).collect(),
    })
}

/// The decision's verdict, once every seed of both its arms is paired.
fn verdict(
    spec: &ExperimentSpec,
    decision: &Decision,
    comparisons: &[Comparison],
) -> Option<Verdict> {
    let comparison = comparisons
        .iter()
        .find(|c| c.arm == decision.adopt && c.baseline == decision.over)?;
    let paired = comparison
        .tracks
        .iter()
        .find(|t| t.set == decision.tracks)?;
    if paired.seeds.len() < spec.all_seeds().len() {
        return None;
    }
    let value = match decision.statistic {
        DecisionStatistic::MeanDifference => Some(paired.mean_difference),
        DecisionStatistic::IntervalLow => paired.interval.map(|i| i.low),
    };
    Some(Verdict {
        decision: decision.clone(),
        value,
        adopted: value.is_some_and(|v| v > decision.above),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::PolicyRule;

    fn record(track: u64, episodic_return: f64, end_reason: &str, tiles: u64) -> EpisodeRecord {
        EpisodeRecord {
            episode: track,
            seed: TrackSet::Test.first_seed() + track,
            steps: 1000,
            decisions: 1000,
            episodic_return,
            clipped_return: None,
            tiles_visited: tiles,
            total_tiles: 100,
            exploration_rate: 0.0,
            td_loss: None,
            q_values: None,
            global_step: 0,
            wall_time_s: 0.0,
            end_reason: end_reason.into(),
        }
    }

    fn result(arm: &str, seed: u64, test_returns: &[f64]) -> RunResult {
        let records = test_returns
            .iter()
            .enumerate()
            .map(|(i, &r)| record(i as u64, r, "terminated", 100))
            .collect();
        RunResult {
            arm: arm.into(),
            run: RunFacts {
                seed,
                trained_by: None,
                policy: PolicyRule::Best.choose(&[], 3).unwrap(),
                episodes_trained: 3,
                decisions: 30,
                wall_s: 1.0,
            },
            evaluations: BTreeMap::from([(TrackSet::Test, records)]),
        }
    }

    fn spec() -> ExperimentSpec {
        serde_json::from_value(serde_json::json!({
            "name": "t",
            "seeds": [0, 1],
            "arms": [{"name": "A", "preset": "kerb"}, {"name": "B", "preset": "kerb"}],
            "evaluation": {"tracks": [{"set": "test", "episodes": 3}]},
            "decision": {"adopt": "B", "over": "A", "tracks": "test"},
        }))
        .unwrap()
    }

    #[test]
    fn endings_are_counted_as_the_results_count_them() {
        assert_eq!(
            Ending::of(&record(0, 900.0, "terminated", 95)),
            Ending::Finished
        );
        assert_eq!(
            Ending::of(&record(0, 300.0, "terminated", 40)),
            Ending::Lost
        );
        assert_eq!(
            Ending::of(&record(0, 800.0, "truncated", 99)),
            Ending::Limit
        );
        assert_eq!(Ending::of(&record(0, -5.0, "total-floor", 1)), Ending::Lost);
    }

    #[test]
    fn arms_are_paired_on_seeds_and_tracks_and_the_decision_waits_for_every_seed() {
        let spec = spec();
        let mut results = vec![
            result("A", 0, &[900.0, 910.0, 920.0]),
            result("B", 0, &[905.0, 910.0, 930.0]),
            result("A", 1, &[800.0, 900.0, 850.0]),
        ];
        let partial = summarize(&spec, &results);
        assert_eq!((partial.runs_done, partial.runs_total), (3, 4));
        assert_eq!(partial.verdict, None);
        assert_eq!(partial.comparisons[0].tracks[0].seeds, [0]);
        results.push(result("B", 1, &[790.0, 900.0, 870.0]));
        let summary = summarize(&spec, &results);
        let paired = &summary.comparisons[0].tracks[0];
        assert_eq!(paired.seeds, [0, 1]);
        assert_eq!(paired.pairs, 6);
        assert_eq!(paired.per_seed, [5.0, (-10.0 + 0.0 + 20.0) / 3.0]);
        assert_eq!(paired.mean_difference, 25.0 / 6.0);
        // Differences 5, 0, 10, -10, 0, 20: three wins, two ties, one loss.
        assert_eq!(paired.probability_of_improvement, 4.0 / 6.0);
        let verdict = summary.verdict.as_ref().unwrap();
        assert!(verdict.adopted);
        assert_eq!(verdict.value, Some(25.0 / 6.0));
        let a = &summary.arms[0].tracks[0];
        assert_eq!(
            (a.seeds, a.mean, a.lowest_run, a.lowest_episode),
            (2, 880.0, 850.0, 800.0)
        );
        assert_eq!(summary.arms[0].runs[0].tracks[0].finished, 3);

        // A decision the other way round is one comparison, read as it is written.
        let mut reversed = spec.clone();
        reversed.decision.as_mut().unwrap().adopt = "A".into();
        reversed.decision.as_mut().unwrap().over = "B".into();
        let summary = summarize(&reversed, &results);
        assert_eq!(summary.comparisons.len(), 1);
        assert_eq!(
            (
                summary.comparisons[0].arm.as_str(),
                summary.comparisons[0].baseline.as_str()
            ),
            ("A", "B")
        );
        assert_eq!(
            summary.comparisons[0].tracks[0].mean_difference,
            -25.0 / 6.0
        );
        assert!(!summary.verdict.unwrap().adopted);
    }
}
