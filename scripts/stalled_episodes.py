#!/usr/bin/env python3
"""Counts the step-limit episodes of an evaluation in which the car stood still.

    scripts/stalled_episodes.py CHECKPOINT EVAL_CSV [KERB_BINARY]

EVAL_CSV is a `kerb eval --out` file of CHECKPOINT (standard rules). Every episode in it that
reached the step limit with more than 20 tiles missing is played again with `kerb eval --gif`
(the same track seed, so the same episode) and counted as standing still when the view above
the HUD is the same (mean absolute difference under 1 of 255) over the episode's last 100
frames. Prints one line: episodes, finished, long limit laps, standing still, and the median
frame from which those stood. Needs Pillow (`pip install pillow`) to read the GIFs.
"""

import csv
import os
import subprocess
import sys
import tempfile

from PIL import Image, ImageChops, ImageSequence, ImageStat

MISSING_TILES = 20
STILL_FRAMES = 100
STILL_DIFFERENCE = 1.0
VIEW_ROWS = 168  # of the GIF's 192: the rows above the HUD (84 of 96 at scale 2)


def view_frames(gif_path):
    """The gray view above the HUD of every frame of a GIF."""
    with Image.open(gif_path) as gif:
        return [f.convert("L").crop((0, 0, gif.width, VIEW_ROWS)) for f in ImageSequence.Iterator(gif)]


def difference(a, b):
    """Mean absolute pixel difference of two gray frames."""
    return ImageStat.Stat(ImageChops.difference(a, b)).mean[0]


def still_since(frames):
    """The first frame from which the view no longer changes, or None if it changed within the
    last STILL_FRAMES frames."""
    last = frames[-1]
    if len(frames) <= STILL_FRAMES or difference(last, frames[-1 - STILL_FRAMES]) >= STILL_DIFFERENCE:
        return None
    start = len(frames) - 1 - STILL_FRAMES
    while start > 0 and difference(last, frames[start - 1]) < STILL_DIFFERENCE:
        start -= 1
    return start


def replay_gif(kerb, checkpoint, seed, gif_path):
    """Plays one evaluation episode again and records it."""
    subprocess.run(
        [kerb, "eval", "--checkpoint", checkpoint, "--episodes", "1", "--seed", seed,
         "--rules", "standard", "--threads", "1", "--gif", gif_path],
        check=True, capture_output=True,
    )


def main():
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    checkpoint, eval_csv = sys.argv[1], sys.argv[2]
    kerb = sys.argv[3] if len(sys.argv) == 4 else "target/release/kerb"
    with open(eval_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    long_limit = [
        r for r in rows
        if r["end_reason"] == "truncated" and int(r["total_tiles"]) - int(r["tiles_visited"]) > MISSING_TILES
    ]
    starts = []
    with tempfile.TemporaryDirectory() as tmp:
        gif_path = os.path.join(tmp, "episode.gif")
        for row in long_limit:
            replay_gif(kerb, checkpoint, row["seed"], gif_path)
            start = still_since(view_frames(gif_path))
            if start is not None:
                starts.append(start)
    finished = sum(r["end_reason"] == "terminated" for r in rows)
    median = sorted(starts)[len(starts) // 2] if starts else None
    print(f"{eval_csv}: {len(rows)} episodes, {finished} finished, {len(long_limit)} at the step limit "
          f"with over {MISSING_TILES} tiles missing, {len(starts)} of them standing still over their "
          f"last {STILL_FRAMES} frames (median since frame {median})")


if __name__ == "__main__":
    main()
