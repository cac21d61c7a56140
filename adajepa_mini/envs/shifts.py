"""Test-time distribution shifts for PushObj observations.

Pixel corruptions (applied to every returned frame, fresh noise per frame from the env's seeded RNG):

- ``blur``: Gaussian blur. ``shift_level`` is the sigma *at 224 px* (the paper's resolution; default 2,
  13x13 kernel there) and is scaled to the image size: sigma_px = level * image_size / 224.
- ``snp1`` / ``snp5``: salt and pepper; ``shift_level`` is the density of white pixels (default 0.01 /
  0.05), with as many black pixels again.
- ``dark``: brightness times ``shift_level`` (default 0.5).

Colour shifts (the object is drawn red; ``shift_level`` is ignored): ``red_block``, ``red_anchor``,
``red_agent``.
"""
from __future__ import annotations

import math

import numpy as np

PIXEL_SHIFTS = ("blur", "snp1", "snp5", "dark")
COLOUR_SHIFTS = ("red_block", "red_anchor", "red_agent")
SHIFTS = PIXEL_SHIFTS + COLOUR_SHIFTS
DEFAULT_LEVELS = {"blur": 2.0, "snp1": 0.01, "snp5": 0.05, "dark": 0.5}
PAPER_RESOLUTION = 224


def check_shift(shift: str | None, level: float | None = None) -> float | None:
    """Validate a shift name and level; return the effective level (None for no shift / colour)."""
    if shift is None:
        return None
    if shift not in SHIFTS:
        raise ValueError(f"unknown shift {shift!r}; valid shifts: None, {', '.join(SHIFTS)}")
    if shift in COLOUR_SHIFTS:
        return None
    level = DEFAULT_LEVELS[shift] if level is None else float(level)
    if not math.isfinite(level) or level < 0 or (shift.startswith("snp") and level > 0.5):
        raise ValueError(f"bad shift_level {level!r} for {shift!r}: need a finite value >= 0"
                         + (" and <= 0.5" if shift.startswith("snp") else ""))
    return level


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
    """Apply a pixel corruption (no-op for None or colour shifts)."""
    if shift is None or shift in COLOUR_SHIFTS:
        return img
    if shift == "blur":
        return blur(img, level * img.shape[0] / PAPER_RESOLUTION)
    if shift in ("snp1", "snp5"):
        return salt_and_pepper(img, level, rng)
    if shift == "dark":
        return np.clip(img.astype(np.float32) * level + 0.5, 0, 255).astype(np.uint8)
    raise ValueError(f"unknown shift {shift!r}; valid shifts: None, {', '.join(SHIFTS)}")
