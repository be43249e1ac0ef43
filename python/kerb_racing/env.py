"""kerb's CarRacing-v3 as a ``gymnasium.Env``: Gymnasium's constructor, spaces and episode
contract, with the physics and the drawing in Rust."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from kerb_racing import _kerb_racing

#: The render modes kerb can draw ("human" needs a window, which kerb does not open).
RENDER_MODES = ["human", "rgb_array", "state_pixels"]
#: The window of ``render_mode="human"`` (height, width), Gymnasium's WINDOW_H x WINDOW_W.
WINDOW_SIZE = (800, 1000)
#: The lap rules: Gymnasium's (the lap check never fires) and the fixed one (PR #1670).
LAP_RULES = ("reference", "fixed")
#: Seeds kerb's NumPy-exact PCG64 seeding takes (Gymnasium takes any int >= 0).
SEED_LIMIT = 2**64


def observation_space() -> spaces.Box:
    """The 96x96 RGB observation space, as Gymnasium's."""
    shape = (_kerb_racing.STATE_H, _kerb_racing.STATE_W, 3)
    return spaces.Box(low=0, high=255, shape=shape, dtype=np.uint8)


def action_space(continuous: bool) -> spaces.Space[Any]:
    """``Box([-1, 0, 0], [1, 1, 1])`` (steer, gas, brake) or ``Discrete(5)`` (nothing, right,
    left, gas, brake), as Gymnasium's."""
    if continuous:
        return spaces.Box(
            np.array([-1, 0, 0], dtype=np.float32),
            np.array([1, 1, 1], dtype=np.float32),
            dtype=np.float32,
        )
    return spaces.Discrete(5)


def check_options(render_mode: str | None, lap_rule: str) -> None:
    """Refuses, with the reason, the options kerb cannot honour."""
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(
            f"render_mode must be None or one of {RENDER_MODES}, got {render_mode!r}"
        )
    if lap_rule not in LAP_RULES:
        raise ValueError(f"lap_rule must be one of {LAP_RULES}, got {lap_rule!r}")


def randomize_option(options: dict[str, Any] | None) -> bool:
    """Gymnasium's ``options["randomize"]``: new colours at this reset (the default) or the
    last episode's; only read under ``domain_randomize``."""
    if isinstance(options, dict) and "randomize" in options:
        return bool(options["randomize"])
    return True


def checked_seed(seed: int | None) -> int | None:
    """A seed kerb can take (Gymnasium's own check, in ``Env.reset``, runs first)."""
    if seed is not None and seed >= SEED_LIMIT:
        raise ValueError(f"seed must be below 2**64 for kerb, got {seed}")
    return seed


class CarRacing(gym.Env[np.ndarray, Any]):
    """Gymnasium's ``CarRacing-v3``, seed for seed: the same track for the same seed, the same
    rewards and flags, the same 96x96 observation (see the repository's docs/FRAMES.md for the
    pixels that differ from pygame's by a level or two at polygon edges).

    Args:
        render_mode: None, "human" (a 1000x800 pygame window at ``render_fps``, drawn at
            every reset and step, as Gymnasium's; needs pygame: ``pip install pygame-ce``),
            "rgb_array" (the 600x400 frame with the HUD; skid marks are not drawn) or
            "state_pixels" (the 96x96 observation).
        verbose: accepted for Gymnasium's signature; kerb prints nothing.
        lap_complete_percent: visited fraction the fixed lap rule needs (0.95).
        domain_randomize: draw the road, background and grass colours from the env's
            generator at each reset, before the track, as Gymnasium does (so a seed's track
            differs from its plain one); ``reset(options={"randomize": False})`` keeps the
            last episode's colours (Gymnasium's defaults before any are drawn).
        continuous: ``Box(3)`` actions if True (the default), ``Discrete(5)`` if False.
        lap_rule: "reference" (Gymnasium's: an episode ends when every tile is visited) or
            "fixed" (touching tile 0 with more than ``lap_complete_percent`` visited ends it).

    The env itself never truncates: ``gymnasium.make("kerb_racing/CarRacing-v3")`` adds
    Gymnasium's ``TimeLimit`` of 1,000 steps, as for Gymnasium's own env.
    """

    metadata = {"render_modes": RENDER_MODES, "render_fps": 50}

    def __init__(
        self,
        render_mode: str | None = None,
        verbose: bool = False,
        lap_complete_percent: float = 0.95,
        domain_randomize: bool = False,
        continuous: bool = True,
        lap_rule: str = "reference",
    ) -> None:
        check_options(render_mode, lap_rule)
        self._core = _kerb_racing.Env(
            bool(continuous),
            lap_rule,
            float(lap_complete_percent),
            None,
            bool(domain_randomize),
        )
        self._stream_started = False
        self._human: Window | None = None
        self.render_mode = render_mode
        self.continuous = bool(continuous)
        self.lap_complete_percent = float(lap_complete_percent)
        self.lap_rule = lap_rule
        self.domain_randomize = bool(domain_randomize)
        self.verbose = verbose
        self.observation_space = observation_space()
        self.action_space = action_space(self.continuous)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts an episode: on the track of ``seed``, or without one on the next track of
        the env's random stream (a fresh env's stream starts from a random seed, as
        Gymnasium's). ``options["randomize"]`` (default True) chooses new colours under
        ``domain_randomize``; other options are ignored, as by Gymnasium's env. Returns the
        first observation and an empty info dict."""
        super().reset(seed=checked_seed(seed))
        if seed is None and not self._stream_started:
            seed = int(self.np_random.integers(SEED_LIMIT, dtype=np.uint64))
        self._stream_started = True
        observation = self._core.reset(seed, randomize_option(options))
        if self.render_mode == "human":
            self.render()
        return observation, {}

    @property
    def road_color(self) -> np.ndarray:
        """The road's colour this episode (each tile adds its stripe until touched)."""
        return np.array(self._core.colours()[0])

    @property
    def bg_color(self) -> np.ndarray:
        """The background's colour this episode."""
        return np.array(self._core.colours()[1])

    @property
    def grass_color(self) -> np.ndarray:
        """The grass squares' colour this episode."""
        return np.array(self._core.colours()[2])

    def step(
        self, action: Any
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One step (1/50 s). ``info`` holds ``tiles_visited``, ``total_tiles``, ``speed``,
        ``on_grass``, ``steps`` and, on termination, ``lap_finished`` (Gymnasium's key).

        Raises ``TypeError`` for an action of the wrong kind, ``ValueError`` for one outside
        the action space (NaN included), and ``gymnasium.error.ResetNeeded`` before ``reset``.
        """
        result = self._core.step(action)
        if self.render_mode == "human":
            self.render()
        return result

    def render(self) -> np.ndarray | None:
        """The current frame in ``render_mode``: 400x600x3 for "rgb_array", 96x96x3 for
        "state_pixels"; for "human" None, the 1000x800 surface shown in the window; None
        (with Gymnasium's warning) when no render mode was given."""
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode. "
                'You can specify the render_mode at initialization, e.g. render_mode="rgb_array"'
            )
            return None
        if self.render_mode == "rgb_array":
            return self._core.render_video()
        if self.render_mode == "human":
            self._window().show(self._core.render_window(), self.metadata["render_fps"])
            return None
        return self._core.render_observation()

    def _window(self) -> "Window":
        if self._human is None:
            self._human = Window()
        return self._human

    def close(self) -> None:
        """Closes the window of ``render_mode="human"``, if one is open."""
        if self._human is not None:
            self._human.close()
            self._human = None
        super().close()

    @property
    def track(self) -> np.ndarray:
        """The current track's centre line, one row ``[alpha, beta, x, y]`` per tile (the
        values of Gymnasium's ``env.unwrapped.track``)."""
        return self._core.track()

    @property
    def episode_return(self) -> float:
        """Sum of the rewards returned this episode."""
        return self._core.episode_return()

    def __deepcopy__(self, memo: dict[int, Any]) -> CarRacing:
        """Refuses with the reason: the physics state lives in Rust."""
        raise TypeError(
            "kerb_racing.CarRacing cannot be copied: its physics state lives in Rust; make a "
            "new env with the same arguments and reset it with the same seed instead"
        )


class Window:
    """The pygame window of ``render_mode="human"``: Gymnasium's 1000x800 surface, shown at
    the env's frame rate. pygame is imported only here, so the package needs it only for
    this mode (as Gymnasium's ``box2d`` extra brings it for its own env)."""

    def __init__(self) -> None:
        try:
            import pygame
        except ImportError as e:
            raise gym.error.DependencyNotInstalled(
                'render_mode="human" needs pygame: pip install pygame-ce'
            ) from e
        self._pygame = pygame
        # The display only: a window needs no sound (and a server often has no sound card).
        pygame.display.init()
        self._screen = pygame.display.set_mode((WINDOW_SIZE[1], WINDOW_SIZE[0]))
        pygame.display.set_caption("kerb_racing CarRacing-v3")
        self._clock = pygame.time.Clock()

    def show(self, frame: np.ndarray, fps: int) -> None:
        """Draws ``frame`` (height x width x 3) and waits for the next frame's time."""
        pygame = self._pygame
        pygame.event.pump()
        self._clock.tick(fps)
        surface = pygame.surfarray.make_surface(np.ascontiguousarray(frame.swapaxes(0, 1)))
        self._screen.blit(surface, (0, 0))
        pygame.display.flip()

    def close(self) -> None:
        """Closes the window."""
        self._pygame.display.quit()
