"""Type stubs for the compiled core (``python/src/``); use ``kerb_racing.CarRacing`` and
``kerb_racing.CarRacingVec`` rather than these classes."""

from typing import Any

import numpy as np

STATE_W: int
STATE_H: int
VIDEO_W: int
VIDEO_H: int
MAX_EPISODE_STEPS: int
TRACK_SETS: dict[str, tuple[int, int]]

class Env:
    """One CarRacing environment."""

    def __init__(
        self,
        continuous: bool,
        lap_rule: str,
        lap_complete_percent: float,
        max_episode_steps: int | None,
        domain_randomize: bool,
    ) -> None: ...
    def reset(self, seed: int | None, randomize: bool) -> np.ndarray: ...
    def colours(
        self,
    ) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]: ...
    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]: ...
    def render_observation(self) -> np.ndarray: ...
    def render_video(self) -> np.ndarray: ...
    def render_window(self) -> np.ndarray: ...
    def track(self) -> np.ndarray: ...
    def episode_return(self) -> float: ...

class VecEnv:
    """N CarRacing environments stepped by the calling thread and ``num_threads - 1`` kept
    helper threads."""

    num_threads: int
    step_pending: bool

    def __init__(
        self,
        num_envs: int,
        continuous: bool,
        lap_rule: str,
        lap_complete_percent: float,
        max_episode_steps: int | None,
        num_threads: int,
        autoreset: str,
        domain_randomize: bool,
    ) -> None: ...
    def reset(self, seeds: list[int | None], randomize: bool) -> np.ndarray: ...
    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]: ...
    def step_async(self, actions: np.ndarray) -> None: ...
    def step_wait(
        self,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]: ...
    def __len__(self) -> int: ...
