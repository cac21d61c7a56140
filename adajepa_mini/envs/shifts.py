"""Test-time distribution shifts for PushObj observations.

Pixel corruptions (applied to every returned frame, fresh noise per frame from the env's seeded RNG):

- ``blur``: Gaussian blur. ``shift_level`` is the sigma *at 224 px* (the paper's resolution; default 2,
  13x13 kernel there) and is scaled to the image size: sigma_px = level * image_size / 224.
- ``snp1`` / ``snp5``: salt and pepper; ``shift_level`` is the density of white pixels (default 0.01 /
  0.05), with as many black pixels again.
- ``dark``: brightness times ``shift_level`` (default 0.5).

Colour shifts (the object is drawn red; they take no ``shift_level``): ``red_block``, ``red_anchor``,
``red_agent``.

Valid levels are in :data:`SHIFT_LEVEL_RANGES` (closed intervals), checked before any work: the blur
sigma is bounded so the kernel stays small (at most 16 at 224 px, i.e. 7% of the image side: a
kernel of 2 * ceil(3 * 16 * size / 224) + 1 taps, 29 at 64 px; results/ use up to 14), a salt-and-pepper density is at most
0.5 (as many black pixels again), and ``dark`` multiplies the brightness by a factor in [0, 1].
"""
from __future__ import annotations

import math

import numpy as np

from ..validation import check_number

PIXEL_SHIFTS = ("blur", "snp1", "snp5", "dark")
COLOUR_SHIFTS = ("red_block", "red_anchor", "red_agent")
SHIFTS = PIXEL_SHIFTS + COLOUR_SHIFTS
DEFAULT_LEVELS = {"blur": 2.0, "snp1": 0.01, "snp5": 0.05, "dark": 0.5}
SHIFT_LEVEL_RANGES = {"blur": (0.0, 16.0), "snp1": (0.0, 0.5), "snp5": (0.0, 0.5), "dark": (0.0, 1.0)}
"""closed range of ``shift_level`` per pixel shift (blur: sigma at 224 px; snp: density; dark: factor)"""
PAPER_RESOLUTION = 224


def check_shift(shift: str | None, level: float | None = None) -> float | None:
    """Validate a shift name and level; return the effective level (None for no shift / colour).

    A level given without a pixel shift (no shift, or a colour shift) is refused rather than ignored.
    """
    if shift is None or shift in COLOUR_SHIFTS:
        if level is not None:
            raise ValueError(f"shift_level {level!r} needs a pixel shift ({', '.join(PIXEL_SHIFTS)}); "
                             f"shift {shift!r} takes no level")
        return None
    if not isinstance(shift, str) or shift not in SHIFTS:
        raise ValueError(f"unknown shift {shift!r}; valid shifts: None, {', '.join(SHIFTS)}")
    if level is None:
        return DEFAULT_LEVELS[shift]
    return check_number(f"shift_level for {shift!r}", level, *SHIFT_LEVEL_RANGES[shift])


def gaussian_kernel(sigma: float) -> np.ndarray:
    """A normalised 1-D Gaussian kernel with radius ceil(3 sigma) (13 taps for sigma 2)."""
    radius = max(1, int(math.ceil(3 * sigma)))
    x = np.arange(-radius, radius + 1, dtype=np.float32)
    k = np.exp(-0.5 * (x / max(sigma, 1e-6)) ** 2)
    return k / k.sum()


def blur(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """Separable Gaussian blur of a uint8 HxWx3 image (reflect padding)."""
    if sigma_px <= 0:
        return img
    k = gaussian_kernel(sigma_px)
    r = len(k) // 2
    out = img.astype(np.float32)
    for axis in (0, 1):
        pad = [(0, 0)] * 3
        pad[axis] = (r, r)
        p = np.pad(out, pad, mode="reflect")
        n = out.shape[axis]
        acc = np.zeros_like(out)
        for i, w in enumerate(k):
            acc += w * (p[i:i + n] if axis == 0 else p[:, i:i + n])
        out = acc
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def salt_and_pepper(img: np.ndarray, density: float, rng: np.random.Generator) -> np.ndarray:
    """Set a ``density`` fraction of pixels to white and as many to black."""
    u = rng.random(img.shape[:2])
    out = img.copy()
    out[u < density] = 255
    out[(u >= density) & (u < 2 * density)] = 0
    return out


def apply_pixel_shift(img: np.ndarray, shift: str | None, level: float | None,
                      rng: np.random.Generator) -> np.ndarray:
    """Apply a pixel corruption (no-op for None or colour shifts); the level is checked first."""
    if shift is None or shift in COLOUR_SHIFTS:
        return img
    level = check_shift(shift, level)
    if shift == "blur":
        return blur(img, level * img.shape[0] / PAPER_RESOLUTION)
    if shift in ("snp1", "snp5"):
        return salt_and_pepper(img, level, rng)
    if shift == "dark":
        return np.clip(img.astype(np.float32) * level + 0.5, 0, 255).astype(np.uint8)
    raise ValueError(f"unknown shift {shift!r}; valid shifts: None, {', '.join(SHIFTS)}")
