"""Records Gymnasium 1.4.0's domain randomisation, for kerb-env's tests/domain_randomize.rs.

Run with Gymnasium installed (`pip install "gymnasium[box2d]==1.4.0"`):

    python3 crates/kerb-env/tests/data/record_domain_randomize.py > crates/kerb-env/tests/data/domain_randomize.json

For a sequence of resets of one `CarRacing-v3(domain_randomize=True)` (seeded, unseeded, and
with `options={"randomize": False}`), each reset's road, background and grass colours (as
floats to read, and as the bits of each IEEE double, which the test compares: a JSON reader
need not round a decimal to the nearest double), its track's first point and tile count (the colours are drawn from the env's
generator before the track, so they move the track), and, after 50 steps of no action (the
camera's zoom settled), the observation's three most common colours with their pixel counts:
the flat grass, background and road, as the colours come out of pygame's drawing and
smoothscale.
"""

import json
import struct

import gymnasium as gym
import numpy as np

env = gym.make("CarRacing-v3", domain_randomize=True).unwrapped
resets = [
    {"seed": 0},
    {"seed": 1},
    {"seed": 2},
    {"seed": 3},
    {"seed": 7},
    {},
    {"options": {"randomize": False}},
    {},
    {"seed": 7, "options": {"randomize": False}},
]
def bits(values):
    return [struct.unpack("<Q", struct.pack("<d", float(v)))[0] for v in values]


records = []
for kwargs in resets:
    env.reset(**kwargs)
    first = env.track[0]
    for _ in range(50):
        obs, *_ = env.step(np.zeros(3, dtype=np.float32))
    colours, counts = np.unique(obs.reshape(-1, 3), axis=0, return_counts=True)
    common = np.argsort(-counts, kind="stable")[:3]
    records.append(
        {
            "seed": kwargs.get("seed"),
            "randomize": kwargs.get("options", {}).get("randomize", True),
            "road": [float(c) for c in env.road_color],
            "background": [float(c) for c in env.bg_color],
            "grass": [float(c) for c in env.grass_color],
            "bits": {
                "road": bits(env.road_color),
                "background": bits(env.bg_color),
                "grass": bits(env.grass_color),
            },
            "tiles": len(env.track),
            "first_point": [float(v) for v in first],
            "common_colours": [
                {"colour": [int(v) for v in colours[i]], "pixels": int(counts[i])} for i in common
            ],
        }
    )
print(json.dumps({"gymnasium": gym.__version__, "resets": records}, indent=1))
