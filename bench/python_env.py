#!/usr/bin/env python3
"""Steps/s from Python: kerb_racing (single env through gymnasium.make, the bare env, and the
vector env on 1 and 2 threads) against Gymnasium's CarRacing-v3 and EnvPool's, in one sitting.

    python3 -m venv "$VENV"      # outside the repository
    $VENV/bin/pip install "gymnasium[box2d]==1.4.0" envpool ./python
    $VENV/bin/python bench/python_env.py --repeat 3 --json out.json

Every variant: a seeded uniform-random policy over the action space (actions drawn before the
timed loop), episodes of at most 1,000 steps from reset(seed), only step calls timed. Prints
one JSON object: per variant the steps/s of each repeat and their median.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import gymnasium as gym
import numpy as np


def random_actions(space: gym.Space[Any], count: int, seed: int) -> list[Any]:
    """``count`` actions from the space, seeded."""
    space.seed(seed)
    return [space.sample() for _ in range(count)]


def single(make: Callable[[], gym.Env[Any, Any]], steps: int, seed: int) -> float:
    """Steps/s of one env: episodes from reset(seed + k), resets not timed."""
    env = make()
    actions = random_actions(env.action_space, steps, seed)
    env.reset(seed=seed)
    elapsed, episode = 0.0, 0
    for action in actions:
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        elapsed += time.perf_counter() - start
        if terminated or truncated:
            episode += 1
            env.reset(seed=seed + episode)
    env.close()
    return steps / elapsed


def vector(make: Callable[[], Any], batches: int, seed: int) -> float:
    """Env steps/s of a vector env (its own autoreset), batched step calls timed."""
    envs = make()
    actions = random_actions(envs.action_space, batches, seed)
    envs.reset(seed=seed)
    start = time.perf_counter()
    for action in actions:
        envs.step(action)
    elapsed = time.perf_counter() - start
    envs.close()
    return batches * envs.num_envs / elapsed


def envpool_vector(num_envs: int, batches: int, seed: int) -> float:
    """EnvPool's CarRacing-v3 (gymnasium API), synchronous, one thread per env."""
    import envpool

    envs = envpool.make_gymnasium("CarRacing-v3", num_envs=num_envs, seed=seed)
    space = envs.action_space
    space.seed(seed)
    actions = [np.stack([space.sample() for _ in range(num_envs)]) for _ in range(batches)]
    envs.reset()
    start = time.perf_counter()
    for action in actions:
        envs.step(action)
    return batches * num_envs / (time.perf_counter() - start)


def variants(args: argparse.Namespace) -> dict[str, Callable[[], float]]:
    """Every measurement, by name."""
    import kerb_racing

    steps, seed = args.steps, args.seed
    found: dict[str, Callable[[], float]] = {
        "gymnasium CarRacing-v3 (gym.make)": lambda: single(
            lambda: gym.make("CarRacing-v3"), args.gym_steps, seed
        ),
        "kerb_racing/CarRacing-v3 (gym.make)": lambda: single(
            lambda: gym.make(kerb_racing.ENV_ID), steps, seed
        ),
        "kerb_racing.CarRacing (bare, TimeLimit only)": lambda: single(
            lambda: gym.wrappers.TimeLimit(kerb_racing.CarRacing(), 1000), steps, seed
        ),
    }
    for threads in (1, 2):
        found[f"kerb_racing.CarRacingVec(4 envs, {threads} thread(s))"] = (
            lambda threads=threads: vector(
                lambda: kerb_racing.CarRacingVec(4, num_threads=threads), steps // 4, seed
            )
        )
    if not args.no_envpool:
        for n in (1, 2):
            found[f"envpool CarRacing-v3 ({n} env(s))"] = lambda n=n: envpool_vector(
                n, args.gym_steps * 4 // n, seed
            )
    return found


def main() -> None:
    """Runs every variant ``--repeat`` times, interleaved, and prints the JSON."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=20_000, help="kerb env steps per run")
    parser.add_argument("--gym-steps", type=int, default=1_500, help="Gymnasium steps per run")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-envpool", action="store_true")
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    runs: dict[str, list[float]] = {}
    for _ in range(args.repeat):
        for name, run in variants(args).items():
            try:
                runs.setdefault(name, []).append(run())
            except ImportError as e:
                runs[name] = []
                print(f"{name}: unavailable ({e})")
    result = {
        "python": platform.python_version(),
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "load_average": os.getloadavg(),
        "steps_per_s": {
            name: {"runs": [round(x) for x in r], "median": round(statistics.median(r)) if r else None}
            for name, r in runs.items()
        },
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
