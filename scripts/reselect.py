#!/usr/bin/env python3
"""Replays a run's checkpoint selection and early stop on more validation tracks, offline.

    scripts/reselect.py VALIDATION_CSV EXTRA_CSV [PATIENCE AFTER]
    scripts/reselect.py VALIDATION_CSV - [PATIENCE AFTER]

VALIDATION_CSV is a run's in-training validations (`training_evaluations.csv`, or a
docs/results NAME_validation.csv): one row per evaluated checkpoint, `episode` and `mean` over
`count` tracks. EXTRA_CSV has the same columns for the same checkpoints on further validation
tracks (for the `kerb` preset's 100, those from 2,000,100: `kerb eval --checkpoint
RUN/checkpoints/episode_E.safetensors --episodes 100 --seed 2000100` for each E), or is `-`
for none: the run's own means, to try another early-stop rule on the same evaluations. Each
checkpoint's mean over all its tracks is the count-weighted mean of the two; the run's rule is then applied to those means as
`kerb train` applies it (`RunProgress::patience_spent`): a mean that beats the best so far
becomes the best, and after the evaluation at episode E the run stops once E ≥ AFTER and
E − best episode ≥ PATIENCE evaluations (defaults: the preset's 4 evaluations of every 50
episodes, from 800). Prints each checkpoint's combined mean, then the selected episode and
where the run would stop. Exact for the episodes the run evaluated: a run that trained further
than the rule stops it would have trained the same episodes (evaluation does not touch
training), and one that stopped sooner leaves the later checkpoints unknown, which it says.
Standard library only.
"""
import csv
import sys


def track_count(row):
    """Tracks behind a validation row's mean (the oldest files call the column `episodes`)."""
    return int(row["count"] if "count" in row else row["episodes"])


def evaluations(path):
    """{episode: (count, mean)} of a validation CSV."""
    rows = csv.DictReader(open(path, newline=""))
    return {int(r["episode"]): (track_count(r), float(r["mean"])) for r in rows}


def combined_means(validation_csv, extra_csv):
    """(episode, mean over every track) for each evaluated checkpoint, in episode order."""
    own = sorted(evaluations(validation_csv).items())
    if extra_csv == "-":
        return [(episode, mean) for episode, (_, mean) in own]
    extra = evaluations(extra_csv)
    means = []
    for episode, (count, mean) in own:
        extra_count, extra_mean = extra[episode]
        total = count + extra_count
        means.append((episode, (mean * count + extra_mean * extra_count) / total))
    return means


def select(means, interval, patience, after):
    """(selected episode, stop episode or None) under `kerb train`'s early-stop rule."""
    best_episode, best = None, None
    for episode, mean in means:
        if best is None or mean > best:
            best_episode, best = episode, mean
        if episode >= after and episode - best_episode >= patience * interval:
            return best_episode, episode
    return best_episode, None


def main(argv):
    if len(argv) not in (3, 5):
        sys.exit(__doc__)
    patience, after = (int(argv[3]), int(argv[4])) if len(argv) == 5 else (4, 800)
    means = combined_means(argv[1], argv[2])
    interval = means[1][0] - means[0][0] if len(means) > 1 else means[0][0]
    for episode, mean in means:
        print(f"{episode},{mean:.4f}")
    selected, stop = select(means, interval, patience, after)
    last = means[-1][0]
    where = f"stops after episode {stop}" if stop else f"does not stop by episode {last}"
    if stop is None:
        where += " (the last evaluated: the budget, or the recorded run stopped here first)"
    print(f"selected episode {selected}; {where}")


if __name__ == "__main__":
    main(sys.argv)
