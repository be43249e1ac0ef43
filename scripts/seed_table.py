#!/usr/bin/env python3
"""Prints docs/RESULTS.md's per-seed table of reported runs (scripts/report_run.sh's files).

    scripts/seed_table.py NAME [NAME ...]

For each NAME it reads docs/results/NAME_episodes.csv (the training log), NAME_validation.csv
(the in-training validations), NAME_test_standard.csv and NAME_test_seed_test.csv (the selected
checkpoint on the test tracks) and, when there, NAME_time.txt (GNU time's `-v` report of the
training process) and prints one markdown row: the selected episode (the first best validation
mean, as the run keeps it), its validation mean, the test mean ± std, min, how the test episodes
ended (eval_summary.py's finished / limit / lost), the seed-test mean, the episodes trained,
the decisions, the wall and CPU time. Then the mean over the rows. Standard library only.
"""
import csv
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from eval_summary import endings  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "results")


def rows(name, suffix):
    return list(csv.DictReader(open(os.path.join(RESULTS, f"{name}_{suffix}.csv"), newline="")))


def returns(episode_rows):
    return [float(r["episodic_return"]) for r in episode_rows]


def time_report(name):
    """(wall seconds, CPU seconds) from GNU time's -v report, or None."""
    path = os.path.join(RESULTS, f"{name}_time.txt")
    if not os.path.exists(path):
        return None
    fields = {}
    for line in open(path):
        key, _, value = line.strip().rpartition(": ")
        fields[key] = value
    wall = 0.0
    for part in fields["Elapsed (wall clock) time (h:mm:ss or m:ss)"].split(":"):
        wall = wall * 60 + float(part)
    cpu = float(fields["User time (seconds)"]) + float(fields["System time (seconds)"])
    return wall, cpu


def row(name):
    validations = rows(name, "validation")
    best = max(validations, key=lambda r: float(r["mean"]))  # max keeps the first of equals
    standard_rows = rows(name, "test_standard")
    standard = returns(standard_rows)
    seed_test = returns(rows(name, "test_seed_test"))
    ends = endings(standard_rows)
    episodes = rows(name, "episodes")
    decisions = sum(int(r["decisions"]) for r in episodes)
    times = time_report(name)
    timing = f"{times[0]:,.0f} s | {times[1]:,.0f} s ({times[1] / times[0]:.2f} cores)" if times else "— | —"
    cells = [
        name,
        best["episode"],
        f"{float(best['mean']):.1f}",
        f"**{statistics.fmean(standard):.1f}** ± {statistics.pstdev(standard):.1f}",
        f"{min(standard):.1f}",
        f"{ends['finished']} / {ends['limit']} / {ends['lost']}",
        f"{statistics.fmean(seed_test):.1f} ± {statistics.pstdev(seed_test):.1f}",
        f"{len(episodes):,}",
        f"{decisions:,}",
        timing,
    ]
    return "| " + " | ".join(cells) + " |", statistics.fmean(standard), min(standard)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    print(
        "| run | selected episode | validation mean | test mean ± std (standard) | min | "
        "finished / limit / lost | seed-test mean ± std | episodes trained | decisions | "
        "wall | CPU |"
    )
    print("|" + " --- |" * 11)
    means, minima = [], []
    for name in sys.argv[1:]:
        line, mean, low = row(name)
        print(line)
        means.append(mean)
        minima.append(low)
    print(
        f"\nmean over {len(means)} runs: {statistics.fmean(means):.1f}; "
        f"lowest run {min(means):.1f}; lowest episode {min(minima):.1f}"
    )
