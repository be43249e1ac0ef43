//! `kerb plot`: a run directory's `episodes.csv`, its in-training evaluations and any
//! evaluation CSVs as a learning-curve PNG or SVG, the picture the paper's Figure 2 shows.

use super::PlotArgs;
use super::train_cmd::{EVALUATIONS_CSV, EvaluationCsvRow};
use anyhow::{Context, bail};
use kerb_agent::run::{EpisodeRecord, ReturnSummary};
use kerb_plot::{EvalPoint, EvalSeries, LearningCurve};
use serde::de::DeserializeOwned;
use std::path::{Path, PathBuf};

/// Draws the curve and writes it to `--out`.
pub(super) fn plot(args: &PlotArgs) -> anyhow::Result<()> {
    let episodes = read_episodes(&args.run.join("episodes.csv"))?;
    let mut points = args
        .eval_csv
        .iter()
        .map(|spec| evaluation(spec))
        .collect::<anyhow::Result<Vec<EvalPoint>>>()?;
    points.sort_by(|a, b| a.episode.total_cmp(&b.episode));
    let evaluations = [
        training_evaluations(&args.run)?,
        EvalSeries {
            label: args.eval_label.clone(),
            points,
        },
    ]
    .into_iter()
    .filter(|series| !series.points.is_empty())
    .collect();
    let curve = LearningCurve {
        title: args.title.clone().unwrap_or_else(|| run_name(&args.run)),
        returns: returns_by_episode(&episodes),
        evaluations,
        reference: args.reference.map(|r| (r, args.reference_label.clone())),
        window: args.window,
    };
    let picture = match args.out.extension().and_then(|e| e.to_str()) {
        Some(e) if e.eq_ignore_ascii_case("svg") => curve.to_svg()?.into_bytes(),
        _ => curve.to_png()?,
    };
    std::fs::write(&args.out, picture)
        .with_context(|| format!("Failed to write {}", args.out.display()))?;
    let evaluations: usize = curve.evaluations.iter().map(|s| s.points.len()).sum();
    eprintln!(
        "{} episodes, {evaluations} evaluations -> {}",
        episodes.len(),
        args.out.display()
    );
    Ok(())
}

/// Every row of an episodes CSV (`kerb train`'s or `kerb eval --out`'s).
fn read_episodes(path: &Path) -> anyhow::Result<Vec<EpisodeRecord>> {
    read_rows(path, "episodes")
}

/// Every row of a CSV of kerb's, `kind` naming the file in the error when a row does not read.
fn read_rows<T: DeserializeOwned>(path: &Path, kind: &str) -> anyhow::Result<Vec<T>> {
    let mut reader = csv::Reader::from_path(path)
        .with_context(|| format!("Failed to open {}", path.display()))?;
    reader
        .deserialize()
        .collect::<Result<Vec<T>, _>>()
        .with_context(|| format!("{} is not a kerb {kind} file", path.display()))
}

/// The run's in-training evaluations as a series; empty when the run has none (a run that
/// never evaluated writes no file).
fn training_evaluations(run: &Path) -> anyhow::Result<EvalSeries> {
    let path = run.join(EVALUATIONS_CSV);
    let rows: Vec<EvaluationCsvRow> = if path.exists() {
        read_rows(&path, "evaluations")?
    } else {
        Vec::new()
    };
    let points = rows
        .iter()
        .map(|r| EvalPoint {
            episode: r.episode as f64,
            mean: r.mean,
            std: r.std,
        })
        .collect();
    Ok(EvalSeries {
        label: "in-training evaluations (mean ± std)".into(),
        points,
    })
}

/// Returns indexed by episode number; an episode missing from the file is a gap.
fn returns_by_episode(episodes: &[EpisodeRecord]) -> Vec<f64> {
    let len = episodes.iter().map(|e| e.episode + 1).max().unwrap_or(0);
    let mut returns = vec![f64::NAN; len as usize];
    for e in episodes {
        returns[e.episode as usize] = e.episodic_return;
    }
    returns
}

/// One `--eval-csv` argument as a point: mean and std of its returns at its episode.
fn evaluation(spec: &str) -> anyhow::Result<EvalPoint> {
    let (episode, path) = parse_eval_spec(spec)?;
    let returns: Vec<f64> = read_episodes(&path)?
        .iter()
        .map(|e| e.episodic_return)
        .collect();
    let summary = ReturnSummary::of(&returns)
        .with_context(|| format!("{} holds no episodes", path.display()))?;
    Ok(EvalPoint {
        episode: episode as f64,
        mean: summary.mean,
        std: summary.std,
    })
}

/// `EPISODE=FILE`, or `FILE` whose stem ends in the episode number.
fn parse_eval_spec(spec: &str) -> anyhow::Result<(u64, PathBuf)> {
    if let Some((episode, file)) = spec.split_once('=')
        && let Ok(episode) = episode.trim().parse()
    {
        return Ok((episode, PathBuf::from(file)));
    }
    let path = PathBuf::from(spec);
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
    let digits: String = stem
        .chars()
        .rev()
        .take_while(char::is_ascii_digit)
        .collect::<Vec<char>>()
        .into_iter()
        .rev()
        .collect();
    match digits.parse() {
        Ok(episode) => Ok((episode, path)),
        Err(_) => bail!(
            "--eval-csv {spec}: give the checkpoint's episode as EPISODE=FILE, \
             or end the file name with it (eval_800.csv)"
        ),
    }
}

fn run_name(dir: &Path) -> String {
    let name = dir
        .canonicalize()
        .ok()
        .and_then(|d| d.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| dir.display().to_string());
    format!("learning curve: {name}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(episode: u64, episodic_return: f64) -> EpisodeRecord {
        EpisodeRecord {
            episode,
            seed: episode,
            steps: 100,
            decisions: 34,
            episodic_return,
            clipped_return: Some(-1.5),
            tiles_visited: 4,
            total_tiles: 280,
            exploration_rate: 0.9,
            td_loss: None,
            q_values: Some(0.25),
            global_step: 100 * (episode + 1),
            wall_time_s: 0.1,
            end_reason: "negative-streak".into(),
        }
    }

    fn write_csv(path: &Path, rows: &[EpisodeRecord]) {
        let mut writer = csv::Writer::from_path(path).unwrap();
        for row in rows {
            writer.serialize(row).unwrap();
        }
        writer.flush().unwrap();
    }

    /// A run directory whose `episodes.csv` holds episodes 0–29, episode i returning i.
    fn run_of_30_episodes() -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        write_csv(
            &dir.path().join("episodes.csv"),
            &(0..30).map(|i| record(i, i as f64)).collect::<Vec<_>>(),
        );
        dir
    }

    #[test]
    fn eval_specs_name_their_episode() {
        assert_eq!(
            parse_eval_spec("800=a/b.csv").unwrap(),
            (800, PathBuf::from("a/b.csv"))
        );
        assert_eq!(
            parse_eval_spec("runs/eval_1300.csv").unwrap(),
            (1300, PathBuf::from("runs/eval_1300.csv"))
        );
        assert!(parse_eval_spec("eval.csv").is_err());
    }

    #[test]
    fn missing_episodes_are_gaps() {
        let returns = returns_by_episode(&[record(0, 1.0), record(2, 3.0)]);
        assert_eq!(returns.len(), 3);
        assert!(returns[1].is_nan());
        assert_eq!((returns[0], returns[2]), (1.0, 3.0));
    }

    #[test]
    fn plots_a_run_directory_with_evaluations() {
        let dir = run_of_30_episodes();
        let eval = dir.path().join("eval_20.csv");
        write_csv(&eval, &[record(0, 10.0), record(1, 14.0)]);
        let out = dir.path().join("curve.png");
        let args = PlotArgs {
            run: dir.path().to_path_buf(),
            out: out.clone(),
            eval_csv: vec![eval.display().to_string()],
            eval_label: "evaluation mean ± std".into(),
            reference: Some(829.0),
            reference_label: "human 829".into(),
            window: 5,
            title: None,
        };
        plot(&args).unwrap();
        assert_eq!(&std::fs::read(&out).unwrap()[..4], b"\x89PNG");
        assert_eq!(
            evaluation(&eval.display().to_string()).unwrap(),
            EvalPoint {
                episode: 20.0,
                mean: 12.0,
                std: 2.0
            }
        );
    }

    #[test]
    fn the_runs_own_evaluations_are_a_series_of_their_own() {
        let dir = run_of_30_episodes();
        std::fs::write(
            dir.path().join(EVALUATIONS_CSV),
            "episode,rules,count,mean,std,min,max\n\
             10,standard,5,4.5,1.5,2.0,7.0\n\
             20,standard,5,9.0,2.0,6.0,12.0\n",
        )
        .unwrap();
        let test = dir.path().join("test.csv");
        write_csv(&test, &[record(0, 11.0), record(1, 13.0)]);
        let out = dir.path().join("curve.svg");
        let args = PlotArgs {
            run: dir.path().to_path_buf(),
            out: out.clone(),
            eval_csv: vec![format!("20={}", test.display())],
            eval_label: "test tracks".into(),
            reference: None,
            reference_label: String::new(),
            window: 5,
            title: None,
        };
        plot(&args).unwrap();
        let svg = std::fs::read_to_string(&out).unwrap();
        assert!(svg.contains("in-training evaluations (mean ± std)"));
        assert!(svg.contains("test tracks"));
        assert_eq!(training_evaluations(dir.path()).unwrap().points.len(), 2);

        std::fs::write(dir.path().join(EVALUATIONS_CSV), "not,a\nkerb,file\n").unwrap();
        let err = plot(&args).unwrap_err();
        assert!(
            format!("{err:#}").contains("not a kerb evaluations file"),
            "{err:#}"
        );
    }

    #[test]
    fn a_missing_run_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let args = PlotArgs {
            run: dir.path().join("nope"),
            out: dir.path().join("x.png"),
            eval_csv: vec![],
            eval_label: String::new(),
            reference: None,
            reference_label: String::new(),
            window: 20,
            title: None,
        };
        assert!(plot(&args).is_err());
    }
}
