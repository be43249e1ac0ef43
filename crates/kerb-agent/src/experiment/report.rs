//! An experiment's summary as Markdown, the tables `docs/RESULTS.md` includes as they are:
//! each arm's runs, the arms' statistics, the paired comparisons, and the verdict.

use super::stats::Interval;
use super::summary::{ArmSummary, Comparison, ExperimentSummary, PairedTracks, RunSummary};
use crate::run::eval::TrackSet;
use std::fmt::Write;

/// The Markdown report of `summary`.
pub fn markdown(summary: &ExperimentSummary) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "## Experiment `{}` ({} of {} runs)\n",
        summary.name, summary.runs_done, summary.runs_total
    );
    let sets = track_sets(summary);
    for arm in &summary.arms {
        write_arm_runs(&mut out, arm, &sets);
    }
    write_arm_statistics(&mut out, summary, &sets);
    for comparison in &summary.comparisons {
        write_comparison(&mut out, comparison);
    }
    if let Some(v) = &summary.verdict {
        let value = v.value.map_or("none".to_string(), |x| format!("{x:+.2}"));
        let _ = writeln!(
            out,
            "**Decision** (written before the runs): adopt `{}` over `{}` if the {} of the paired {} differences is above {}. Value: {value}. **{}**.\n",
            v.decision.adopt,
            v.decision.over,
            v.decision.statistic,
            v.decision.tracks,
            v.decision.above,
            if v.adopted { "Adopted" } else { "Not adopted" }
        );
    }
    let s = &summary.statistics;
    let _ = writeln!(
        out,
        "Intervals: {:.0} % percentile bootstrap, {} resamples, NumPy `default_rng({})`; per arm over seeds, paired over seeds and then tracks. IQM: the interquartile mean of every episode.",
        s.confidence * 100.0,
        s.resamples,
        s.bootstrap_seed
    );
    out
}

/// The track sets the summary reports, in the protocol's order.
fn track_sets(summary: &ExperimentSummary) -> Vec<TrackSet> {
    let mut sets: Vec<TrackSet> = Vec::new();
    let every = summary
        .arms
        .iter()
        .flat_map(|a| &a.runs)
        .flat_map(|r| &r.tracks);
    for t in every {
        if !sets.contains(&t.set) {
            sets.push(t.set);
        }
    }
    sets
}

fn write_arm_runs(out: &mut String, arm: &ArmSummary, sets: &[TrackSet]) {
    let overrides = if arm.set.is_empty() {
        String::new()
    } else {
        let pairs: Vec<String> = arm.set.iter().map(|(k, v)| format!("{k}={v}")).collect();
        format!(", set {}", pairs.join(" "))
    };
    let _ = writeln!(
        out,
        "### Arm `{}` (preset `{}`{overrides})\n",
        arm.name, arm.preset
    );
    let mut header = String::from("| seed | policy (episodes) |");
    let mut rule = String::from("| ---: | --- |");
    for set in sets {
        let _ = write!(
            header,
            " {set} mean ± std | min | finished / limit / lost |"
        );
        rule.push_str(" --- | ---: | --- |");
    }
    header.push_str(" episodes | decisions | wall |");
    rule.push_str(" ---: | ---: | ---: |");
    let _ = writeln!(out, "{header}\n{rule}");
    for run in &arm.runs {
        let _ = writeln!(out, "{}", run_row(run, sets));
    }
    out.push('\n');
}

fn run_row(summary: &RunSummary, sets: &[TrackSet]) -> String {
    let run = &summary.run;
    let members: Vec<String> = run
        .policy
        .members
        .iter()
        .map(|m| m.episode.to_string())
        .collect();
    let mut row = format!(
        "| {} | {} {} |",
        run.seed,
        run.policy.rule,
        members.join(", ")
    );
    for set in sets {
        match summary.tracks.iter().find(|t| t.set == *set) {
            Some(t) => {
                let _ = write!(
                    row,
                    " {:.1} ± {:.1} | {:.1} | {} / {} / {} |",
                    t.returns.mean, t.returns.std, t.returns.min, t.finished, t.limit, t.lost
                );
            }
            None => row.push_str(" – | – | – |"),
        }
    }
    let shared = run
        .trained_by
        .as_ref()
        .map_or(String::new(), |owner| format!(" (`{owner}`'s run)"));
    let _ = write!(
        row,
        " {}{shared} | {} | {:.0} s |",
        run.episodes_trained, run.decisions, run.wall_s
    );
    row
}

fn interval(i: Option<Interval>) -> String {
    i.map_or("–".into(), |i| format!("[{:.1}, {:.1}]", i.low, i.high))
}

fn write_arm_statistics(out: &mut String, summary: &ExperimentSummary, sets: &[TrackSet]) {
    let _ = writeln!(out, "### Arms\n");
    let _ = writeln!(
        out,
        "| arm | tracks | seeds | mean ± s.e. | 95 % interval | IQM | lowest run | lowest episode |\n| --- | --- | ---: | --- | --- | ---: | ---: | ---: |"
    );
    for arm in &summary.arms {
        for set in sets {
            let Some(t) = arm.tracks.iter().find(|t| t.set == *set) else {
                continue;
            };
            let se = t.standard_error.map_or("–".into(), |s| format!("{s:.1}"));
            let _ = writeln!(
                out,
                "| {} | {set} | {} | **{:.1}** ± {se} | {} | {:.1} | {:.1} | {:.1} |",
                arm.name,
                t.seeds,
                t.mean,
                interval(t.interval),
                t.interquartile_mean,
                t.lowest_run,
                t.lowest_episode
            );
        }
    }
    out.push('\n');
}

fn write_comparison(out: &mut String, c: &Comparison) {
    let _ = writeln!(out, "### `{}` − `{}`, paired\n", c.arm, c.baseline);
    let _ = writeln!(
        out,
        "| tracks | seeds | pairs | mean difference | 95 % interval | P(improvement) | per seed |\n| --- | --- | ---: | ---: | --- | ---: | --- |"
    );
    for t in &c.tracks {
        let _ = writeln!(out, "{}", paired_row(t));
    }
    out.push('\n');
}

fn paired_row(t: &PairedTracks) -> String {
    let seeds: Vec<String> = t.seeds.iter().map(u64::to_string).collect();
    let per_seed: Vec<String> = t.per_seed.iter().map(|d| format!("{d:+.1}")).collect();
    format!(
        "| {} | {} | {} | {:+.2} | {} | {:.3} | {} |",
        t.set,
        seeds.join(", "),
        t.pairs,
        t.mean_difference,
        interval(t.interval),
        t.probability_of_improvement,
        per_seed.join(", ")
    )
}
