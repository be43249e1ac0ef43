"""render_mode="human": a real pygame window on a real X server (Xvfb, which
scripts/python-tests.sh starts), captured with xwd and compared with the frames kerb draws."""

from __future__ import annotations

import os
import shutil
import struct
import subprocess

import numpy as np
import pytest

from kerb_racing import CarRacing

REQUIRED = bool(os.environ.get("KERB_REQUIRE_SERVICES"))


def display_or_skip() -> None:
    """Skips (fails, under KERB_REQUIRE_SERVICES) without an X display, pygame or xwd."""
    missing = []
    if not os.environ.get("DISPLAY"):
        missing.append("an X display (DISPLAY; run under xvfb-run)")
    for tool in ["xwd", "xwininfo"]:
        if shutil.which(tool) is None:
            missing.append(f"{tool} (Debian's x11-apps)")
    try:
        import pygame  # noqa: F401
    except ImportError:
        missing.append("pygame (pip install pygame-ce)")
    if missing:
        message = "the window test needs " + ", ".join(missing)
        if REQUIRED:
            pytest.fail(message)
        pytest.skip(message)


def window_id(window_name: str) -> str:
    """The X id of the top-level window named `window_name` (SDL names it in a property
    `xwd -name` does not search, so it is found in the root's tree)."""
    tree = subprocess.run(
        ["xwininfo", "-root", "-tree"], check=True, capture_output=True, text=True
    ).stdout
    for line in tree.splitlines():
        if f'"{window_name}"' in line:
            return line.split()[0]
    raise AssertionError(f"no window {window_name!r} on the display:\n{tree}")


def screenshot(window_name: str) -> np.ndarray:
    """The named window's pixels from the X server (`xwd`), as (height, width, 3) uint8."""
    xwd = subprocess.run(
        ["xwd", "-silent", "-id", window_id(window_name)], check=True, capture_output=True
    ).stdout
    return xwd_pixels(xwd)


def xwd_pixels(xwd: bytes) -> np.ndarray:
    """Decodes an XWD dump of a true-colour window with 32 bits per pixel (Xvfb's depth 24).
    The header is 25 big-endian 32-bit fields (X11's XWDFileHeader), then the window name,
    a colour map of 12-byte entries, and the rows of pixels in the dump's byte order."""
    header = struct.unpack(">25I", xwd[:100])
    header_size, version, width, height = header[0], header[1], header[4], header[5]
    byte_order, bits_per_pixel, bytes_per_line = header[7], header[11], header[12]
    masks, ncolors = header[14:17], header[19]
    assert version == 7 and bits_per_pixel == 32, header
    start = header_size + 12 * ncolors
    rows = np.frombuffer(xwd[start : start + height * bytes_per_line], dtype=np.uint8)
    words = rows.reshape(height, bytes_per_line)[:, : width * 4].copy()
    pixels = words.view("<u4" if byte_order == 0 else ">u4").reshape(height, width)
    channels = []
    for mask in masks:
        shift = (mask & -mask).bit_length() - 1
        channels.append((pixels & mask) >> shift)
    return np.stack(channels, axis=-1).astype(np.uint8)


def test_the_window_shows_the_frame_rgb_array_renders() -> None:
    display_or_skip()
    human = CarRacing(render_mode="human")
    video = CarRacing(render_mode="rgb_array")
    try:
        for env in (human, video):
            env.reset(seed=3)
            for _ in range(40):
                env.step(np.array([0.0, 0.5, 0.0], dtype=np.float32))
        shot = screenshot("kerb_racing CarRacing-v3")
        assert shot.shape == (800, 1000, 3)
        # The window shows the whole surface, pixel for pixel.
        np.testing.assert_array_equal(shot, human._core.render_window())
        # The rgb_array frame is that surface at 600x400: compared on a common 3000x800 grid
        # (columns 3 and 5 times, rows once and twice), they differ only where smoothing
        # blends an edge.
        frame = video.render()
        assert frame.shape == (400, 600, 3)
        wide_shot = np.repeat(shot, 3, axis=1).astype(int)
        wide_frame = np.repeat(np.repeat(frame, 5, axis=1), 2, axis=0).astype(int)
        difference = np.abs(wide_shot - wide_frame)
        assert difference.mean() < 1.0, difference.mean()
        assert (difference.max(axis=2) <= 16).mean() > 0.99
    finally:
        human.close()
        video.close()


def test_without_pygame_the_window_is_refused_with_the_install_line(monkeypatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_pygame(name, *args, **kwargs):
        if name == "pygame":
            raise ImportError("no pygame here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pygame)
    import gymnasium as gym

    env = CarRacing(render_mode="human")
    with pytest.raises(gym.error.DependencyNotInstalled, match="pip install pygame-ce"):
        env.reset(seed=0)
