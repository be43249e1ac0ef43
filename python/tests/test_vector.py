"""kerb_racing.CarRacingVec against N single envs in Gymnasium's own SyncVectorEnv."""

from __future__ import annotations

import copy
import pickle
import threading
import time
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.wrappers import TimeLimit

import kerb_racing
from kerb_racing import CarRacing, CarRacingVec

#: Short episodes, so that the runs below cross several autoresets.
EPISODE_STEPS = 25


def assert_same(got: Any, want: Any, where: str = "") -> None:
    """Equal values, dtypes and keys, recursively (infos are dicts of arrays)."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), (where, got.keys(), want.keys())
        for key in want:
            assert_same(got[key], want[key], f"{where}.{key}")
    elif isinstance(want, (tuple, list)):
        assert len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want)):
            assert_same(g, w, f"{where}[{i}]")
    elif isinstance(want, np.ndarray) and want.dtype == object:
        assert got.dtype == object and got.shape == want.shape, where
        for i, (g, w) in enumerate(zip(got, want)):
            assert_same(g, w, f"{where}[{i}]")
    elif isinstance(want, np.ndarray):
        assert isinstance(got, np.ndarray) and got.dtype == want.dtype, (where, got, want)
        np.testing.assert_array_equal(got, want, err_msg=where)
    else:
        assert got == want, (where, got, want)


def random_actions(rng: np.random.Generator, continuous: bool, n: int) -> np.ndarray:
    """Actions inside the space; steer and gas biased so that the cars move."""
    if continuous:
        return np.stack(
            [rng.uniform(-1, 1, n), rng.uniform(0.3, 1, n), rng.uniform(0, 0.2, n)], axis=1
        ).astype(np.float32)
    return rng.integers(0, 5, n)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize("continuous", [True, False])
def test_the_vector_env_equals_n_single_envs_in_a_sync_vector_env(
    mode: AutoresetMode, continuous: bool
) -> None:
    n = 3
    reference = SyncVectorEnv(
        [
            lambda: TimeLimit(CarRacing(continuous=continuous), EPISODE_STEPS)
            for _ in range(n)
        ],
        autoreset_mode=mode,
    )
    kerb = CarRacingVec(
        n,
        continuous=continuous,
        max_episode_steps=EPISODE_STEPS,
        num_threads=2,
        autoreset_mode=mode,
    )
    assert kerb.single_observation_space == reference.single_observation_space
    assert kerb.single_action_space == reference.single_action_space
    assert kerb.action_space == reference.action_space
    assert kerb.metadata["autoreset_mode"] == mode
    assert_same(kerb.reset(seed=40), reference.reset(seed=40), "reset")
    rng = np.random.default_rng(0)
    for t in range(3 * EPISODE_STEPS + 4):
        actions = random_actions(rng, continuous, n)
        assert_same(kerb.step(actions), reference.step(actions), f"step {t}")
    assert_same(kerb.reset(seed=[7, None, 9]), reference.reset(seed=[7, None, 9]), "reseed")
    actions = random_actions(rng, continuous, n)
    assert_same(kerb.step(actions), reference.step(actions), "after reseed")


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_any_thread_count_gives_the_same_results(mode: AutoresetMode) -> None:
    """5 envs (no even split), short episodes (resets inside steps, which move envs from
    thread to thread), and more threads than envs."""
    n, runs = 5, []
    for threads in (1, 2, 3, 7):
        envs = CarRacingVec(
            n, num_threads=threads, max_episode_steps=EPISODE_STEPS, autoreset_mode=mode
        )
        assert envs.num_threads == threads
        obs, _ = envs.reset(seed=3)
        rng = np.random.default_rng(1)
        steps = [envs.step(random_actions(rng, True, n)) for _ in range(2 * EPISODE_STEPS + 3)]
        runs.append((obs, steps, envs.reset(seed=[5, None, 6, None, 7])))
    for run in runs[1:]:
        assert_same(run, runs[0])


def test_arrays_are_new_each_step() -> None:
    """The observation batch is a new array every call (not a buffer reused under the
    caller's feet), and its frames are fully drawn: each equals the single env's."""
    envs = CarRacingVec(2, num_threads=2, max_episode_steps=EPISODE_STEPS)
    singles = [TimeLimit(CarRacing(), EPISODE_STEPS) for _ in range(2)]
    kept, _ = envs.reset(seed=21)
    first = kept.copy()
    for i, single in enumerate(singles):
        np.testing.assert_array_equal(kept[i], single.reset(seed=21 + i)[0])
    for _ in range(EPISODE_STEPS - 1):
        obs, *_ = envs.step(np.tile([0.0, 1.0, 0.0], (2, 1)))
        assert not np.shares_memory(obs, kept)
        for i, single in enumerate(singles):
            np.testing.assert_array_equal(obs[i], single.step(np.array([0.0, 1.0, 0.0]))[0])
    np.testing.assert_array_equal(kept, first)


def test_make_vec_builds_it_with_the_registered_time_limit() -> None:
    envs = gym.make_vec(
        kerb_racing.ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", continuous=False
    )
    assert isinstance(envs.unwrapped, CarRacingVec)
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (2, 96, 96, 3) and obs.dtype == np.uint8
    for step in range(1, 1001):
        _, _, _, truncated, _ = envs.step(np.zeros(2, dtype=np.int64))
        assert truncated.all() == (step == 1000), step


def test_unseeded_envs_start_on_different_tracks() -> None:
    envs = CarRacingVec(2, num_threads=1)
    obs, _ = envs.reset()
    for _ in range(60):  # the zoom-in is over by then, so the frames show the tracks
        obs, *_ = envs.step(np.zeros((2, 3)))
    assert not np.array_equal(obs[0], obs[1])


@pytest.mark.parametrize(
    ("actions", "error", "match"),
    [
        (np.array([[0, 1, 0], [np.nan, 0, 0]]), ValueError, "env 1: .*not a finite"),
        (np.array([[0, 1, 0], [0, 2, 0]]), ValueError, "env 1: .*outside the action space"),
        (np.zeros((3, 3)), ValueError, r"shape \(2, 3\)"),
        (np.zeros(3), ValueError, r"shape \(2, 3\)"),
        (np.array([["a", "b", "c"]] * 2), TypeError, "real numbers"),
        (None, TypeError, "real numbers"),
    ],
)
def test_bad_vector_actions_raise_before_any_env_moves(
    actions: Any, error: type[Exception], match: str
) -> None:
    envs = CarRacingVec(2, num_threads=2)
    envs.reset(seed=0)
    with pytest.raises(error, match=match):
        envs.step(actions)
    _, _, _, _, infos = envs.step(np.zeros((2, 3)))
    np.testing.assert_array_equal(infos["steps"], [1, 1])


def test_bad_discrete_vector_actions_raise() -> None:
    envs = CarRacingVec(2, continuous=False)
    envs.reset(seed=0)
    with pytest.raises(ValueError, match="env 0: .*out of range"):
        envs.step(np.array([5, 0]))
    with pytest.raises(TypeError, match="integers"):
        envs.step(np.array([0.0, 1.0]))


def test_misuse_is_refused_with_clear_errors() -> None:
    with pytest.raises(gym.error.ResetNeeded):
        CarRacingVec(2).step(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="num_envs"):
        CarRacingVec(0)
    with pytest.raises(ValueError, match="num_threads"):
        CarRacingVec(2, num_threads=0)
    with pytest.raises(ValueError, match="not supported"):
        CarRacingVec(2, autoreset_mode=AutoresetMode.DISABLED)
    envs = CarRacingVec(2)
    with pytest.raises(ValueError, match="2 envs"):
        envs.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="reset_mask"):
        envs.reset(options={"reset_mask": np.array([True, False])})
    with pytest.raises(TypeError, match="cannot be (pickled|copied)"):
        pickle.dumps(envs)
    with pytest.raises(TypeError, match="cannot be copied"):
        copy.deepcopy(envs)


def test_steps_release_the_gil() -> None:
    """A Python thread keeps running while the envs step (it would stall if the GIL were
    held for the whole batch)."""
    envs = CarRacingVec(2, num_threads=1, continuous=False)
    envs.reset(seed=0)
    ticks = 0
    stop = threading.Event()

    def count() -> None:
        nonlocal ticks
        while not stop.is_set():
            ticks += 1
            time.sleep(0)

    counter = threading.Thread(target=count)
    counter.start()
    try:
        before = ticks
        for _ in range(200):
            envs.step(np.zeros(2, dtype=np.int64))
        assert ticks > before
    finally:
        stop.set()
        counter.join()


def test_domain_randomize_in_the_vector_env_is_each_envs() -> None:
    envs = CarRacingVec(2, domain_randomize=True)
    singles = [CarRacing(domain_randomize=True) for _ in range(2)]
    for options in [None, {"randomize": False}, {"randomize": True}]:
        seeds = [11, 12] if options is None else None
        observations, _ = envs.reset(seed=seeds, options=options)
        for i, single in enumerate(singles):
            expected, _ = single.reset(seed=None if seeds is None else seeds[i], options=options)
            np.testing.assert_array_equal(observations[i], expected)


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_step_async_then_step_wait_is_step(threads: int, mode: AutoresetMode) -> None:
    """Bit for bit, across autoresets, with Python work between the two halves."""
    n, runs = 4, []
    for split in (False, True):
        envs = CarRacingVec(
            n, num_threads=threads, max_episode_steps=EPISODE_STEPS, autoreset_mode=mode
        )
        envs.reset(seed=8)
        rng = np.random.default_rng(2)
        steps = []
        for _ in range(2 * EPISODE_STEPS + 3):
            actions = random_actions(rng, True, n)
            if split:
                envs.step_async(actions)
                busy = sum(range(2_000))  # the caller's own work while the helpers step
                assert busy
                steps.append(envs.step_wait())
            else:
                steps.append(envs.step(actions))
        runs.append(steps)
    assert_same(runs[1], runs[0])


def test_async_misuse_raises_gymnasiums_errors() -> None:
    envs = CarRacingVec(2, num_threads=2)
    with pytest.raises(gym.error.NoAsyncCallError):
        envs.step_wait()
    with pytest.raises(gym.error.ResetNeeded):
        envs.step_async(np.zeros((2, 3)))
    envs.reset(seed=0)
    with pytest.raises(ValueError, match="env 1"):
        envs.step_async(np.array([[0, 1, 0], [0, 2, 0]]))
    with pytest.raises(gym.error.NoAsyncCallError):  # the refused call started nothing
        envs.step_wait()
    envs.step_async(np.zeros((2, 3)))
    for call in (
        lambda: envs.step(np.zeros((2, 3))),
        lambda: envs.step_async(np.zeros((2, 3))),
        lambda: envs.reset(seed=0),
    ):
        with pytest.raises(gym.error.AlreadyPendingCallError):
            call()
    _, _, _, _, infos = envs.step_wait()
    np.testing.assert_array_equal(infos["steps"], [1, 1])


def test_an_env_dropped_with_a_step_pending_finishes_it_first() -> None:
    for _ in range(20):
        envs = CarRacingVec(4, num_threads=2)
        envs.reset(seed=0)
        envs.step_async(np.zeros((4, 3)))
        del envs  # must not free the observation array under the helpers' feet
