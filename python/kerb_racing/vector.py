"""N kerb CarRacing envs as one ``gymnasium.vector.VectorEnv``, stepped in Rust threads with
the GIL released, observations written into one NumPy array and ``info`` built in Rust in
Gymnasium's vector layout (Python-side work per call is serial, so it is kept to a few
checks)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from gymnasium.error import AlreadyPendingCallError, NoAsyncCallError
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from kerb_racing import _kerb_racing
from kerb_racing.env import (
    SEED_LIMIT,
    action_space,
    check_options,
    checked_seed,
    observation_space,
    randomize_option,
)

#: The autoreset modes supported, by the name the Rust core knows them.
AUTORESET_MODES = {
    AutoresetMode.NEXT_STEP: "next_step",
    AutoresetMode.SAME_STEP: "same_step",
}


def default_threads(num_envs: int) -> int:
    """One thread per env, at most one per CPU this process may use."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    return max(1, min(num_envs, cpus))


class CarRacingVec(VectorEnv):
    """``num_envs`` CarRacing-v3 envs, each equal to a ``kerb_racing.CarRacing`` in
    Gymnasium's ``TimeLimit`` (bit for bit: the tests compare it with a ``SyncVectorEnv`` of
    those), stepped on ``num_threads`` Rust threads.

    Args:
        num_envs: how many envs.
        continuous, lap_complete_percent, domain_randomize, lap_rule: as ``CarRacing``.
        max_episode_steps: truncation after this many steps (1,000, the registered
            ``TimeLimit``); None for none.
        num_threads: threads that step the envs, the calling thread included (it steps
            envs too, with ``num_threads - 1`` kept helpers beside it; default: one per env, at
            most one per usable CPU).
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` (the default, Gymnasium 1.x's) or
            ``SAME_STEP`` (the last observation in ``info["final_obs"]``, the last info in
            ``info["final_info"]``). ``DISABLED`` is not supported.
        render_mode: must be None (render the single env instead).

    ``reset(seed=s)`` seeds env i with ``s + i``, as ``SyncVectorEnv`` does; a list gives
    each env its own seed.

    ``step_async(actions)`` and ``step_wait()`` split a step as Gymnasium's ``AsyncVectorEnv``
    does: the helper threads start stepping at once while the caller does other work (a
    training update, logging), and ``step_wait`` steps what is left on the calling thread and
    returns what ``step`` would have, bit for bit.
    """

    def __init__(
        self,
        num_envs: int,
        *,
        continuous: bool = True,
        lap_complete_percent: float = 0.95,
        domain_randomize: bool = False,
        lap_rule: str = "reference",
        max_episode_steps: int | None = _kerb_racing.MAX_EPISODE_STEPS,
        num_threads: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError("CarRacingVec does not render; use kerb_racing.CarRacing")
        check_options(None, lap_rule)
        mode = AutoresetMode(autoreset_mode)
        if mode not in AUTORESET_MODES:
            raise ValueError(
                f"autoreset_mode {mode} is not supported; use NEXT_STEP or SAME_STEP"
            )
        self.num_envs = int(num_envs)
        self.continuous = bool(continuous)
        self.autoreset_mode = mode
        self.num_threads = default_threads(self.num_envs) if num_threads is None else num_threads
        self._core = _kerb_racing.VecEnv(
            self.num_envs,
            self.continuous,
            lap_rule,
            float(lap_complete_percent),
            max_episode_steps,
            int(self.num_threads),
            AUTORESET_MODES[mode],
            bool(domain_randomize),
        )
        self._streams_started = np.zeros(self.num_envs, dtype=bool)
        self.metadata = {"autoreset_mode": mode}
        self.render_mode = None
        self.single_observation_space = observation_space()
        self.single_action_space = action_space(self.continuous)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def reset(
        self,
        *,
        seed: int | list[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Resets every env and returns the (N, 96, 96, 3) observations and an empty info."""
        self._refuse_if_pending("reset")
        if options and "reset_mask" in options:
            raise ValueError(
                "partial resets (options['reset_mask']) belong to autoreset_mode DISABLED, "
                "which CarRacingVec does not support"
            )
        if isinstance(seed, np.integer):
            seed = int(seed)
        super().reset(seed=seed if isinstance(seed, int) else None)
        seeds = self._seeds(seed)
        self._streams_started[:] = True
        return self._core.reset(seeds, randomize_option(options)), {}

    def _seeds(self, seed: int | list[int | None] | None) -> list[int | None]:
        """One seed per env, ``SyncVectorEnv``'s way; an env whose stream has not started and
        gets no seed starts from a random one (as a fresh Gymnasium env does)."""
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(
                    f"reset got {len(seeds)} seeds for {self.num_envs} envs"
                )
        for i, s in enumerate(seeds):
            if s is None and not self._streams_started[i]:
                seeds[i] = int(self.np_random.integers(SEED_LIMIT, dtype=np.uint64))
            elif s is not None and (not isinstance(s, (int, np.integer)) or s < 0):
                raise ValueError(f"seed for env {i} must be an int >= 0, got {s!r}")
            checked_seed(seeds[i])
        return seeds

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Steps every env; ``actions`` is (N, 3) for continuous envs, (N,) for discrete.
        Every action is checked before any env moves; a bad one raises ``TypeError`` or
        ``ValueError`` naming the env."""
        self._refuse_if_pending("step")
        return self._core.step(self._batched(actions))

    def step_async(self, actions: Any) -> None:
        """Checks ``actions`` as ``step`` does and starts the step on the ``num_threads - 1``
        helper threads; returns at once (with one thread, all the stepping waits for
        ``step_wait``)."""
        self._refuse_if_pending("step_async")
        self._core.step_async(self._batched(actions))

    def step_wait(
        self,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Finishes the step ``step_async`` started, the calling thread stepping envs too,
        and returns what ``step`` would have."""
        if not self._core.step_pending:
            raise NoAsyncCallError(
                "Calling `step_wait` without any prior call to `step_async`.", "step"
            )
        return self._core.step_wait()

    def _refuse_if_pending(self, what: str) -> None:
        """Gymnasium's ``AlreadyPendingCallError`` while a ``step_async`` awaits its wait."""
        if self._core.step_pending:
            raise AlreadyPendingCallError(
                f"Calling `{what}` while waiting for a pending call to `step` to complete "
                "(call `step_wait` first).",
                "step",
            )

    def _batched(self, actions: Any) -> np.ndarray:
        """The actions as the contiguous float64 (N, 3) or int64 (N,) array the core reads."""
        array = np.asarray(actions)
        kinds, shape, dtype = (
            ("fiu", (self.num_envs, 3), np.float64)
            if self.continuous
            else ("iu", (self.num_envs,), np.int64)
        )
        if array.dtype.kind not in kinds:
            raise TypeError(
                f"actions must be an array of {'real numbers' if self.continuous else 'integers'}"
                f", got dtype {array.dtype}"
            )
        if array.shape != shape:
            raise ValueError(f"actions must have shape {shape}, got {array.shape}")
        return np.ascontiguousarray(array, dtype=dtype)

    def __deepcopy__(self, memo: dict[int, Any]) -> CarRacingVec:
        """Refuses with the reason: the physics state lives in Rust."""
        raise TypeError(
            "kerb_racing.CarRacingVec cannot be copied: its physics state lives in Rust; make "
            "a new one with the same arguments and reset it with the same seed instead"
        )
