"""kerb's CarRacing for Python: Gymnasium's ``CarRacing-v3``, seed for seed, in Rust.

Importing the package registers ``kerb_racing/CarRacing-v3`` with Gymnasium's ``TimeLimit``
of 1,000 steps (``gymnasium.make``), and ``CarRacingVec`` as its vector entry point
(``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``).
"""

from gymnasium.envs.registration import register, registry

from kerb_racing.env import CarRacing
from kerb_racing.vector import CarRacingVec

__all__ = ["CarRacing", "CarRacingVec", "ENV_ID"]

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
