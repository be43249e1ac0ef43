"""kerb's CarRacing for Python: Gymnasium's ``CarRacing-v3``, seed for seed, in Rust.

Importing the package registers ``kerb_racing/CarRacing-v3`` with Gymnasium's ``TimeLimit``
of 1,000 steps (``gymnasium.make``), and ``CarRacingVec`` as its vector entry point
(``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``).
"""

from gymnasium.envs.registration import register, registry

from kerb_racing import _kerb_racing
from kerb_racing.env import CarRacing
from kerb_racing.vector import CarRacingVec

__all__ = ["CarRacing", "CarRacingVec", "ENV_ID", "TRACK_SETS", "track_seeds"]

#: kerb's named track sets, ``{name: (first track seed, tracks)}``: ``test`` (where kerb
#: reports results), ``validation`` (where its runs choose checkpoints) and ``heldout`` (where
#: a choice made on validation is judged). The same definition as kerb's CLI and service.
TRACK_SETS: dict[str, tuple[int, int]] = dict(_kerb_racing.TRACK_SETS)


def track_seeds(name: str, episodes: int | None = None) -> range:
    """The track seeds of set ``name`` (its own count of them unless ``episodes`` is given),
    to pass to ``env.reset(seed=...)`` one by one."""
    if name not in TRACK_SETS:
        raise ValueError(f"{name!r} is not a track set: {', '.join(TRACK_SETS)}")
    first, count = TRACK_SETS[name]
    return range(first, first + (count if episodes is None else episodes))

#: The id ``gymnasium.make`` knows kerb's env by.
ENV_ID = "kerb_racing/CarRacing-v3"

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="kerb_racing.env:CarRacing",
        vector_entry_point="kerb_racing.vector:CarRacingVec",
        max_episode_steps=1000,
        reward_threshold=900,
    )
