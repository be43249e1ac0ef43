#!/usr/bin/env python3
"""Writes experiment_stats.json: the experiment statistics of kerb-agent's `experiment::stats`,
computed independently with NumPy and SciPy on made-up data, for its unit tests to match.

    python3 experiment_stats.py > experiment_stats.json    # numpy 2.4.6, scipy 1.17.1

The protocol, as kerb documents it: generator `numpy.random.default_rng(0)`; 10,000 resamples,
each `rng.integers(0, n, size=n)`; 95 % percentile intervals (`numpy.percentile`, linear). The
paired interval resamples seeds, then each drawn seed's tracks, in that order.
"""
import json

import numpy as np
from scipy import stats

RESAMPLES = 10_000
SEED = 0


def bootstrap_mean_interval(values):
    rng = np.random.default_rng(SEED)
    values = np.asarray(values)
    means = [values[rng.integers(0, len(values), size=len(values))].mean() for _ in range(RESAMPLES)]
    return list(np.percentile(means, [2.5, 97.5]))


def paired_bootstrap_interval(differences):
    rng = np.random.default_rng(SEED)
    means = []
    for _ in range(RESAMPLES):
        seeds = rng.integers(0, len(differences), size=len(differences))
        drawn = []
        for s in seeds:
            tracks = np.asarray(differences[s])
            drawn.append(tracks[rng.integers(0, len(tracks), size=len(tracks))])
        means.append(np.concatenate(drawn).mean())
    return list(np.percentile(means, [2.5, 97.5]))


def main():
    data = np.random.default_rng(2026)
    seed_means = list(np.round(data.normal(915.0, 8.0, size=5), 3))
    episodes = list(np.round(np.concatenate([data.normal(920, 15, 60), data.uniform(-50, 700, 9)]), 2))
    # Paired differences on whole points, so that some are ties.
    differences = [list(np.round(data.normal(2.0, 20.0, size=40))) for _ in range(5)]
    flat = np.concatenate(differences)
    draws = np.random.default_rng(7)
    out = {
        "numpy_integers": {"seed": 7, "n": 5, "values": [int(v) for v in draws.integers(0, 5, size=64)]},
        "seed_means": seed_means,
        "standard_error": float(stats.sem(seed_means)),
        "bootstrap_interval": bootstrap_mean_interval(seed_means),
        "episodes": episodes,
        "interquartile_mean": float(stats.trim_mean(episodes, 0.25)),
        "differences": differences,
        "paired_interval": paired_bootstrap_interval(differences),
        "probability_of_improvement": float(((flat > 0).sum() + (flat == 0).sum() / 2) / len(flat)),
    }
    print(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
