#!/usr/bin/env python3
"""Vector envs from Python, one sitting: kerb_racing's CarRacingVec (1 and 2 threads, 4 and 16
envs) against Gymnasium 1.4.0's AsyncVectorEnv over CarRacing-v3 and EnvPool 1.2.5's
CarRacing-v3, env steps/s.

    python3 -m venv /tmp/benchvenv           # outside the repository
    /tmp/benchvenv/bin/pip install "gymnasium[box2d]==1.4.0" envpool==1.2.5 ./python
    /tmp/benchvenv/bin/python bench/vector_env.py --repeat 5 --json /tmp/vector.json

Every measurement runs in a fresh process (so no variant inherits another's threads, caches or
allocator state), and the variants are interleaved within each repeat, so that a change in the
host's load hits all of them alike. Each one: seeded uniform-random actions over the batched
action space drawn before the timed loop, reset(seed) untimed, then only the batched step
calls timed, their autoresets (episodes of 1,000 steps) included. `--before DIR` adds kerb's
vector env once more from a kerb_racing unpacked in DIR (an older wheel), as "before".

Prints a Markdown table (median env steps/s and the range over the repeats, and each kerb
row's ratio of 2 threads to 1); `--json` also writes every run.

`--overhead` instead measures what a vector step costs on one thread beyond its envs' own
work: µs per `CarRacingVec.step` with 1, 4 and 16 envs (1,000 steps each, in alternating
chunks), and the line through them, µs = serial + N × per_env; `serial`, the part of a call
that does not grow with N, is what threads cannot split. `--before` included.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from typing import Any

#: Env steps per timed run, by implementation: about a second or more of stepping each.
STEPS = {"kerb": 24_000, "before": 24_000, "gymnasium": 1_600, "envpool": 6_000}


@dataclass(frozen=True)
class Variant:
    """One row of the table."""

    impl: str  # kerb, before, gymnasium or envpool
    envs: int
    threads: int  # worker threads (Gymnasium: one process per env)
    mode: str = "sync"  # sync, or async (EnvPool: batches of half the envs)

    @property
    def name(self) -> str:
        """The row's label."""
        threads = "1 process/env" if self.impl == "gymnasium" else f"{self.threads} thr"
        return f"{self.impl} {self.envs} envs {threads} {self.mode}"


def variants(with_before: bool) -> list[Variant]:
    """Every row, in the order each repeat runs them."""
    rows = []
    for envs in (4, 16):
        for threads in (1, 2):
            rows.append(Variant("kerb", envs, threads))
            if with_before:
                rows.append(Variant("before", envs, threads))
            rows.append(Variant("envpool", envs, threads))
        rows.append(Variant("kerb", envs, 2, "async"))
        rows.append(Variant("envpool", envs, 2, "async"))
        rows.append(Variant("gymnasium", envs, envs))
    return rows


def timed_steps(step: Any, actions: list[Any]) -> float:
    """Seconds taken by ``step(a)`` for each of ``actions``."""
    start = time.perf_counter()
    for action in actions:
        step(action)
    return time.perf_counter() - start


def batched_actions(space: Any, count: int, seed: int) -> list[Any]:
    """``count`` seeded samples of a batched action space."""
    space.seed(seed)
    return [space.sample() for _ in range(count)]


def run_kerb(v: Variant, seed: int) -> float:
    """kerb_racing.CarRacingVec's ``step`` (sync), or ``step_async`` then ``step_wait`` with
    nothing between them (async: what splitting the call costs; its gain needs caller work to
    overlap, which this loop has none of)."""
    import kerb_racing

    envs = kerb_racing.CarRacingVec(v.envs, num_threads=v.threads)
    actions = batched_actions(envs.action_space, STEPS[v.impl] // v.envs, seed)
    envs.reset(seed=seed)

    def split(action: Any) -> None:
        envs.step_async(action)
        envs.step_wait()

    step = envs.step if v.mode == "sync" else split
    return len(actions) * v.envs / timed_steps(step, actions)


def run_gymnasium(v: Variant, seed: int) -> float:
    """Gymnasium's AsyncVectorEnv (one subprocess per env) over its own CarRacing-v3."""
    import gymnasium as gym

    envs = gym.make_vec("CarRacing-v3", num_envs=v.envs, vectorization_mode="async")
    try:
        actions = batched_actions(envs.action_space, STEPS[v.impl] // v.envs, seed)
        envs.reset(seed=seed)
        return len(actions) * v.envs / timed_steps(envs.step, actions)
    finally:
        envs.close()


def run_envpool(v: Variant, seed: int) -> float:
    """EnvPool's CarRacing-v3: ``step`` on the whole batch (sync), or ``send``/``recv`` on
    batches of half the envs, the next batch stepping while this one is handed over (async)."""
    import envpool
    import numpy as np

    batch = v.envs if v.mode == "sync" else v.envs // 2
    envs = envpool.make_gymnasium(
        "CarRacing-v3", num_envs=v.envs, batch_size=batch, num_threads=v.threads, seed=seed
    )
    space = envs.action_space
    space.seed(seed)
    count = STEPS[v.impl] // batch
    actions = [np.stack([space.sample() for _ in range(batch)]) for _ in range(count)]
    if v.mode == "sync":
        envs.reset()
        return count * batch / timed_steps(envs.step, actions)
    envs.async_reset()
    start = time.perf_counter()
    for action in actions:
        *_, info = envs.recv()
        envs.send(action, info["env_id"])
    elapsed = time.perf_counter() - start
    envs.recv()
    return count * batch / elapsed


#: The batch sizes the ``--overhead`` fit runs.
OVERHEAD_ENVS = (1, 4, 16)


def overhead(batches: int, seed: int) -> dict[str, float]:
    """µs per one-thread vector step at each of ``OVERHEAD_ENVS``, in alternating chunks of 25
    steps (so that a change in the host's load hits all sizes alike), and the least-squares line
    through them: µs = serial + envs × per_env."""
    import numpy as np
    from kerb_racing import CarRacingVec

    sizes = {}
    for n in OVERHEAD_ENVS:
        envs = CarRacingVec(n, num_threads=1)
        envs.reset(seed=seed)
        sizes[n] = (envs, batched_actions(envs.action_space, batches, seed), [0.0])
    for k in range(0, batches, 25):
        for envs, actions, spent in sizes.values():
            spent[0] += timed_steps(envs.step, actions[k : k + 25])
    us = {n: spent[0] / batches * 1e6 for n, (_, _, spent) in sizes.items()}
    per_env, serial = np.polyfit(list(us), list(us.values()), 1)
    return {"serial_us": serial, "per_env_us": per_env, **{f"{n}_envs_us": t for n, t in us.items()}}


RUNNERS = {"kerb": run_kerb, "before": run_kerb, "gymnasium": run_gymnasium, "envpool": run_envpool}


def child_environment() -> dict[str, str]:
    """The environment of a measuring process: NumPy's OpenBLAS held to one thread (no variant
    uses BLAS, but its idle threads poll for work after start-up, on the same two cores the
    variants' threads want)."""
    return dict(os.environ, PYGAME_HIDE_SUPPORT_PROMPT="1", OPENBLAS_NUM_THREADS="1")


def measure_in_child(v: Variant, seed: int, before: str | None) -> float | None:
    """Steps/s of one run of ``v`` in a fresh interpreter (None if it failed)."""
    env = child_environment()
    if v.impl == "before":
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [before, env.get("PYTHONPATH")]))
    command = [sys.executable, __file__, "--child", json.dumps(asdict(v)), "--seed", str(seed)]
    done = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        print(f"{v.name}: failed\n{done.stderr[-2000:]}", file=sys.stderr)
        return None
    return float(done.stdout.strip().splitlines()[-1])


def summary(runs: dict[str, list[float]]) -> dict[str, dict[str, Any]]:
    """Per row: runs, median, min and max."""
    return {
        name: {
            "runs": [round(x) for x in r],
            "median": round(statistics.median(r)),
            "min": round(min(r)),
            "max": round(max(r)),
        }
        for name, r in runs.items()
        if r
    }


def markdown(rows: list[Variant], stats: dict[str, dict[str, Any]]) -> str:
    """The table: one line per row, kerb's and EnvPool's 2-thread rows with their ratio to
    the same implementation's 1-thread row."""
    lines = [
        "| implementation | envs | threads | mode | env steps/s, median (min–max) | 2 thr / 1 thr |",
        "| --- | ---: | --- | --- | ---: | ---: |",
    ]
    for v in rows:
        s = stats.get(v.name)
        if s is None:
            continue
        ratio = ""
        one = stats.get(Variant(v.impl, v.envs, 1, v.mode).name)
        if v.threads == 2 and v.impl != "gymnasium" and one:
            ratio = f"{s['median'] / one['median']:.2f}×"
        threads = "1 process per env" if v.impl == "gymnasium" else str(v.threads)
        lines.append(
            f"| {v.impl} | {v.envs} | {threads} | {v.mode} | "
            f"{s['median']:,} ({s['min']:,}–{s['max']:,}) | {ratio} |"
        )
    return "\n".join(lines)


def print_overhead(args: argparse.Namespace) -> None:
    """The ``--overhead`` table: medians over the repeats, each run in a fresh process."""
    impls = ["kerb"] + (["before"] if args.before else [])
    runs: dict[str, list[dict[str, float]]] = {impl: [] for impl in impls}
    for _ in range(args.repeat):
        for impl in impls:
            env = child_environment()
            if impl == "before":
                env["PYTHONPATH"] = args.before
            child = json.dumps(asdict(Variant(impl, 1, 1)))
            command = [sys.executable, __file__, "--overhead", "--child", child]
            done = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
            runs[impl].append(json.loads(done.stdout.splitlines()[-1]))
    keys = [f"{n}_envs_us" for n in OVERHEAD_ENVS] + ["per_env_us", "serial_us"]
    print("| implementation | " + " | ".join(keys) + " |")
    print("| --- |" + " ---: |" * len(keys))
    for impl, r in runs.items():
        cells = [
            f"{statistics.median(x[k] for x in r):.1f} "
            f"({min(x[k] for x in r):.1f}–{max(x[k] for x in r):.1f})"
            for k in keys
        ]
        print(f"| {impl} | " + " | ".join(cells) + " |")


def main() -> None:
    """Runs every row ``--repeat`` times, interleaved, each in a fresh process."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", default="", help="run only rows whose label contains this")
    parser.add_argument("--before", default=None, help="a directory holding an older kerb_racing")
    parser.add_argument("--json", default=None)
    parser.add_argument("--overhead", action="store_true", help="the serial part, see above")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        v = Variant(**json.loads(args.child))
        if args.overhead:
            print(json.dumps(overhead(1_000, args.seed)))
        else:
            print(RUNNERS[v.impl](v, args.seed))
        return
    if args.overhead:
        print_overhead(args)
        return
    rows = [v for v in variants(args.before is not None) if args.only in v.name]
    runs: dict[str, list[float]] = {v.name: [] for v in rows}
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    loads = [os.getloadavg()[0]]
    for _ in range(args.repeat):
        for v in rows:
            result = measure_in_child(v, args.seed, args.before)
            if result is not None:
                runs[v.name].append(result)
        loads.append(os.getloadavg()[0])
    stats = summary(runs)
    result = {
        "started": started,
        "finished": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "python": platform.python_version(),
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "load_average_1min_per_repeat": [round(x, 2) for x in loads],
        "steps_per_s": stats,
    }
    if args.json:
        with open(args.json, "w") as f:
            f.write(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "steps_per_s"}))
    print(markdown(rows, stats))


if __name__ == "__main__":
    main()
