"""kerb_racing.CarRacing against Gymnasium's checker, the Rust env and the reference track."""

from __future__ import annotations

import copy
import hashlib
import json
import pickle
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import kerb_racing
from kerb_racing import CarRacing

from conftest import DATA


def sha256(frame: np.ndarray) -> str:
    """The digest the Rust golden file holds for a frame."""
    return hashlib.sha256(np.ascontiguousarray(frame).tobytes()).hexdigest()


@pytest.mark.parametrize("continuous", [True, False])
@pytest.mark.parametrize("render_mode", ["rgb_array", "state_pixels"])
def test_gymnasium_env_checker_passes_without_warnings(
    continuous: bool, render_mode: str
) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(kerb_racing.ENV_ID, continuous=continuous, render_mode=render_mode)
        check_env(env.unwrapped)


def test_gymnasium_env_checker_passes_with_domain_randomize() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(kerb_racing.ENV_ID, domain_randomize=True)
        check_env(env.unwrapped)


def test_domain_randomize_draws_gymnasiums_colours_and_tracks() -> None:
    """Gymnasium 1.4.0's colours and tracks over one env's resets (the golden file the Rust
    tests read: crates/kerb-env/tests/data/domain_randomize.json)."""
    golden = json.loads((DATA / "domain_randomize.json").read_text())["resets"]
    env = CarRacing(domain_randomize=True)
    for reset in golden:
        options = None if reset["randomize"] else {"randomize": False}
        env.reset(seed=reset["seed"], options=options)
        assert env.road_color.tolist() == reset["road"]
        assert env.bg_color.tolist() == reset["background"]
        assert env.grass_color.tolist() == reset["grass"]
        _, _, _, _, info = env.step(np.zeros(3, dtype=np.float32))
        assert info["total_tiles"] == reset["tiles"]


def test_without_domain_randomize_the_colours_are_gymnasiums_defaults() -> None:
    env = CarRacing()
    env.reset(seed=3, options={"randomize": True})
    assert env.road_color.tolist() == [102, 102, 102]
    assert env.bg_color.tolist() == [102, 204, 102]
    assert env.grass_color.tolist() == [102, 230, 102]


def test_the_registered_env_truncates_at_1000_steps() -> None:
    env = gym.make(kerb_racing.ENV_ID, continuous=False)
    assert env.spec is not None and env.spec.max_episode_steps == 1000
    env.reset(seed=1)
    for step in range(1, 1001):
        _, _, terminated, truncated, _ = env.step(0)
        assert not terminated
        assert truncated == (step == 1000), step


@pytest.mark.parametrize("case_index", [0, 1, 2])
def test_a_fixed_action_sequence_gives_the_rust_envs_results_bit_for_bit(
    rollouts: list[dict[str, Any]], case_index: int
) -> None:
    case = rollouts[case_index]
    env = CarRacing(
        continuous=case["continuous"],
        lap_rule=case["lap_rule"],
        lap_complete_percent=case["lap_complete_percent"],
    )
    obs, info = env.reset(seed=case["seed"])
    assert info == {}
    assert sha256(obs) == case["reset_obs_sha256"]
    for t, (action, want) in enumerate(zip(case["actions"], case["steps"], strict=True)):
        if case["continuous"]:
            action = np.array(action, dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        got = {
            "obs_sha256": sha256(obs),
            "reward": reward,
            "terminated": terminated,
            "truncated": truncated,
            "tiles_visited": info["tiles_visited"],
            "speed": info["speed"],
            "on_grass": info["on_grass"],
            "lap_finished": info.get("lap_finished"),
        }
        assert got == want, f"{case['name']} step {t + 1}"
    obs, _ = env.reset()
    assert sha256(obs) == case["next_reset_obs_sha256"], "reset() continues the stream"


def test_the_off_playfield_case_terminates_with_gymnasiums_info(
    rollouts: list[dict[str, Any]],
) -> None:
    last = rollouts[2]["steps"][-1]
    assert (last["terminated"], last["reward"], last["lap_finished"]) == (True, -100.0, False)


def test_the_track_of_seed_0_is_gymnasiums() -> None:
    reference = np.loadtxt(DATA / "gym_track_seed0.csv", delimiter=",", skiprows=1)
    env = CarRacing()
    env.reset(seed=0)
    track = env.track
    assert track.shape == (len(reference), 4)
    # The CSV carries 9 decimals.
    np.testing.assert_allclose(track, reference[:, 1:], rtol=0, atol=1.5e-9)


def test_the_first_step_pays_the_reset_tiles_as_gymnasium() -> None:
    env = CarRacing()
    env.reset(seed=0)
    _, reward, *_ = env.step(np.array([0, 1, 0], dtype=np.float32))
    # spec §6.1: 2000/319 − 0.1 on seed 0 (Gymnasium 1.4.0 gives 6.1696).
    assert reward == pytest.approx(2000 / 319 - 0.1, abs=1e-12)


def test_renders_the_video_frame_and_the_observation() -> None:
    video = CarRacing(render_mode="rgb_array")
    obs, _ = video.reset(seed=2)
    frame = video.render()
    assert frame is not None and frame.shape == (400, 600, 3) and frame.dtype == np.uint8
    assert frame.std() > 0
    pixels = CarRacing(render_mode="state_pixels")
    pixels.reset(seed=2)
    obs, *_ = pixels.step(np.zeros(3, dtype=np.float32))
    np.testing.assert_array_equal(pixels.render(), obs)


def test_seeds_give_the_same_episode_and_unseeded_fresh_envs_differ() -> None:
    a, b = CarRacing(), CarRacing()
    np.testing.assert_array_equal(a.reset(seed=11)[0], b.reset(seed=11)[0])
    np.testing.assert_array_equal(a.track, b.track)
    c, d = CarRacing(), CarRacing()
    c.reset()
    d.reset()
    assert c.track.shape != d.track.shape or not np.array_equal(c.track, d.track)


NAN = float("nan")


@pytest.mark.parametrize(
    ("action", "error", "match"),
    [
        (np.array([NAN, 0, 0], dtype=np.float32), ValueError, "steer.*not a finite"),
        (np.array([0, np.inf, 0]), ValueError, "gas.*not a finite"),
        (np.array([1.5, 0, 0], dtype=np.float32), ValueError, "outside the action space"),
        (np.array([0, 0, -0.1]), ValueError, "outside the action space"),
        (np.zeros(2, dtype=np.float32), ValueError, r"shape \(3,\)"),
        (np.zeros((3, 1), dtype=np.float32), ValueError, r"shape \(3,\)"),
        ([0.0, 1.0], ValueError, "3 values"),
        (np.array(["a", "b", "c"]), TypeError, "real numbers"),
        (np.zeros(3, dtype=np.complex64), TypeError, "real numbers"),
        (np.zeros(3, dtype=bool), TypeError, "real numbers"),
        ("0.1", TypeError, "3 numbers"),
        (None, TypeError, "3 numbers"),
        (0.5, TypeError, "3 numbers"),
        ([0.0, "x", 0.0], TypeError, "3 numbers"),
    ],
)
def test_bad_continuous_actions_raise_and_leave_the_env_usable(
    action: Any, error: type[Exception], match: str
) -> None:
    env = CarRacing()
    env.reset(seed=0)
    with pytest.raises(error, match=match):
        env.step(action)
    _, _, _, _, info = env.step([0.0, 1.0, 0.0])
    assert info["steps"] == 1, "the refused action did not step the env"


@pytest.mark.parametrize(
    ("action", "error", "match"),
    [
        (5, ValueError, "out of range"),
        (-1, ValueError, "out of range"),
        (np.int64(7), ValueError, "out of range"),
        (1.0, TypeError, "integer"),
        ("1", TypeError, "integer"),
        (None, TypeError, "integer"),
        (np.array([1, 2]), TypeError, "integer"),
        (2**70, TypeError, "integer"),
    ],
)
def test_bad_discrete_actions_raise(action: Any, error: type[Exception], match: str) -> None:
    env = CarRacing(continuous=False)
    env.reset(seed=0)
    with pytest.raises(error, match=match):
        env.step(action)
    env.step(np.int64(3))
    env.step(np.array(4))


def test_stepping_or_rendering_before_reset_raises_reset_needed() -> None:
    with pytest.raises(gym.error.ResetNeeded, match="before reset"):
        CarRacing().step(np.zeros(3, dtype=np.float32))
    with pytest.raises(gym.error.ResetNeeded):
        CarRacing(render_mode="rgb_array").render()
    with pytest.raises(gym.error.ResetNeeded):
        gym.make(kerb_racing.ENV_ID).step(np.zeros(3, dtype=np.float32))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"render_mode": "window"}, "render_mode"),
        ({"lap_rule": "lenient"}, "lap_rule"),
        ({"lap_complete_percent": 1.5}, "lap_complete_percent"),
    ],
)
def test_options_kerb_cannot_honour_are_refused(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        CarRacing(**kwargs)


def test_bad_seeds_are_refused() -> None:
    env = CarRacing()
    with pytest.raises(ValueError, match="2\\*\\*64"):
        env.reset(seed=2**64)
    with pytest.raises(gym.error.Error, match="Seed must be"):
        env.reset(seed=-1)


def test_pickling_and_deepcopy_fail_with_a_clear_error() -> None:
    env = gym.make(kerb_racing.ENV_ID)
    env.reset(seed=0)
    with pytest.raises(TypeError, match="cannot be (pickled|copied)"):
        pickle.dumps(env)
    with pytest.raises(TypeError, match="cannot be copied"):
        copy.deepcopy(env)


def test_the_named_track_sets_are_kerbs() -> None:
    assert kerb_racing.TRACK_SETS == {
        "test": (1_000_000, 100),
        "validation": (2_000_000, 200),
        "heldout": (2_000_300, 200),
    }
    assert kerb_racing.track_seeds("heldout", 2) == range(2_000_300, 2_000_302)
    assert len(kerb_racing.track_seeds("test")) == 100
    with pytest.raises(ValueError, match="not a track set"):
        kerb_racing.track_seeds("tset")
