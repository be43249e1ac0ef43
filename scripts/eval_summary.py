#!/usr/bin/env python3
"""Summarises per-episode evaluation CSVs (`kerb eval --out`) the way docs/RESULTS.md reports them.

    scripts/eval_summary.py CSV [CSV ...]

One line per file: episodes, mean ± population std, min, max, and how the episodes ended:
`finished` (the env ended the episode with at least 95 % of the tiles visited: the lap),
`limit` (the 1,000-step limit), `lost` (anything else: the env ended it with fewer tiles, the
car having left the playfield, or `seed-test` rules stopped it early). Standard library only.
"""
import csv
import statistics
import sys


def endings(rows):
    """How many of the episode rows finished, hit the limit or were lost."""
    counts = {"finished": 0, "limit": 0, "lost": 0}
    for r in rows:
        share = int(r["tiles_visited"]) / int(r["total_tiles"])
        if r["end_reason"] == "truncated":
            counts["limit"] += 1
        elif r["end_reason"] == "terminated" and share >= 0.95:
            counts["finished"] += 1
        else:
            counts["lost"] += 1
    return counts


def summary(path):
    rows = list(csv.DictReader(open(path, newline="")))
    returns = [float(r["episodic_return"]) for r in rows]
    counts = endings(rows)
    return (
        f"{path}: {len(returns)} episodes, {statistics.fmean(returns):.1f} ± "
        f"{statistics.pstdev(returns):.1f}, min {min(returns):.1f}, max {max(returns):.1f}, "
        f"finished {counts['finished']}, limit {counts['limit']}, lost {counts['lost']}"
    )


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for path in sys.argv[1:]:
        print(summary(path))
