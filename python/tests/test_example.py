"""The training example runs (a few thousand env steps) so that it cannot rot."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "dqn.py"


def load_example() -> ModuleType:
    """Imports examples/dqn.py as a module."""
    spec = importlib.util.spec_from_file_location("kerb_dqn_example", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_the_dqn_example_trains_for_a_few_thousand_steps() -> None:
    dqn = load_example()
    args = dqn.Args(
        total_timesteps=4_000, learning_starts=500, buffer_size=4_000, target_network_frequency=200
    )
    metrics = dqn.train(args)
    # (4000 − 500) / 2 envs / train_frequency 4 updates.
    assert len(metrics["td_loss"]) >= 400
    assert all(math.isfinite(x) for x in metrics["td_loss"] + metrics["q_values"])
    # 2 envs × 2,000 steps: each env ends at least one episode (the 1,000-step TimeLimit).
    assert len(metrics["episodic_length"]) >= 2
    assert max(metrics["episodic_length"]) <= 1000
    assert metrics["sps"][0] > 0
