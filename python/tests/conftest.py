"""Shared fixtures: the golden data, read from the repository (nothing outside it)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

#: kerb-env's test data: Gymnasium's reference track and kerb's own golden rollouts.
DATA = Path(__file__).resolve().parents[2] / "crates" / "kerb-env" / "tests" / "data"


@pytest.fixture(scope="session")
def rollouts() -> list[dict[str, Any]]:
    """The Rust env's fixed rollouts (crates/kerb-env/tests/rollout_golden.rs)."""
    return json.loads((DATA / "rollouts.json").read_text())["cases"]
