"""Block shapes for PushObj: each shape is a union of non-overlapping axis-aligned boxes.

Coordinates are local body coordinates in world pixels (the world is 512 x 512). The body's
reference point (its ``position`` in the 7-D state) is the local origin (0, 0); for ``T`` this is
the middle of the top edge of the bar, as in the PushT reference. Geometry follows the facts file:

- ``T``: bar 120x30 at y in [0, 30] + stem 30x90 at y in [30, 120]
- ``smallT``: bar 120x40 + stem 40x40
- ``+``: bar 120x40 + two 40x40 arms
- ``L``: 40x80 + 80x40
- ``Z``: two 80x40 boxes offset by 40
- ``square``: 80x80
- ``I``: 40x160

Two mass distributions (the env's ``inertia`` option): the true one (:attr:`Shape.centroid`,
:meth:`Shape.moment`) and the PushT lineage's (:attr:`Shape.lineage_centroid`,
:meth:`Shape.lineage_moment`), whose rule is written out in ``docs/environment.md``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Box = tuple[float, float, float, float]  # x0, y0, x1, y1


@dataclass(frozen=True)
class Shape:
    """A rigid block made of boxes (local coordinates, world pixels)."""

    name: str
    boxes: tuple[Box, ...]

    @property
    def polygons(self) -> list[np.ndarray]:
        """Each box as a (4, 2) array of corners, counter-clockwise."""
        return [np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], dtype=np.float64)
                for x0, y0, x1, y1 in self.boxes]

    @property
    def areas(self) -> np.ndarray:
        return np.array([(x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in self.boxes])

    @property
    def area(self) -> float:
        """Total area in square world pixels."""
        return float(self.areas.sum())

    @property
    def centroid(self) -> np.ndarray:
        """Area-weighted centre of the boxes (the true centre of gravity for uniform density)."""
        centres = np.array([((x0 + x1) / 2, (y0 + y1) / 2) for x0, y0, x1, y1 in self.boxes])
        return (self.areas[:, None] * centres).sum(0) / self.area

    @property
    def symmetry(self) -> int:
        """Order of the shape's rotational symmetry about its centroid (4, 2 or 1): its pose angle is only
        defined modulo 2 pi / symmetry, so probes read cos / sin of symmetry x angle."""
        c = self.centroid
        lo = np.min([b[:2] for b in self.boxes], 0) - c
        hi = np.max([b[2:] for b in self.boxes], 0) - c
        r = float(np.abs(np.concatenate([lo, hi])).max())
        g = np.linspace(-r, r, 97)
        pts = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2) + 0.37   # off-grid, so no point sits on an edge
        inside = lambda q: np.any([(q[:, 0] > x0 - c[0]) & (q[:, 0] < x1 - c[0]) & (q[:, 1] > y0 - c[1])  # noqa: E731
                                   & (q[:, 1] < y1 - c[1]) for x0, y0, x1, y1 in self.boxes], 0)
        base = inside(pts)
        for order in (4, 2):
            a = 2 * np.pi / order
            rot = pts @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
            if np.mean(inside(rot) != base) < 1e-3:
                return order
        return 1

    def moment(self, mass: float) -> float:
        """Moment of inertia about the centre of gravity for a uniform-density body of ``mass``.

        Each box contributes m_i (w^2 + h^2) / 12 plus m_i d_i^2 (parallel axis), with mass split
        by area. (The PushT lineage's value is :meth:`lineage_moment`.)
        """
        c = self.centroid
        total = 0.0
        for (x0, y0, x1, y1), a in zip(self.boxes, self.areas):
            m = mass * a / self.area
            w, h = x1 - x0, y1 - y0
            d2 = ((x0 + x1) / 2 - c[0]) ** 2 + ((y0 + y1) / 2 - c[1]) ** 2
            total += m * (w * w + h * h) / 12.0 + m * d2
        return float(total)


    @property
    def lineage_centroid(self) -> np.ndarray:
        """The PushT lineage's centre of gravity: the unweighted mean of the boxes' centres (pymunk's
        ``(shape1.center_of_gravity + shape2.center_of_gravity) / 2``; (0, 45) for T, whose true one is
        (0, 40.7)). Equal to :attr:`centroid` when the boxes have equal areas."""
        return np.array([((x0 + x1) / 2, (y0 + y1) / 2) for x0, y0, x1, y1 in self.boxes]).mean(0)

    def lineage_moment(self, mass: float) -> float:
        """The PushT lineage's moment of inertia: the number of boxes times the moment of the *first* box
        with the full ``mass`` about the local origin (Diffusion Policy's ``add_tee`` computes
        ``inertia2`` from ``vertices1``: 2 x 1500 = 3000 for T, whose true moment is 1931.6).

        ``pymunk.moment_for_poly(mass, box)`` about the origin is m ((w^2 + h^2) / 12 + |c|^2), c the box
        centre. The lineage only has the T; other shapes get the same rule over their boxes in order.
        """
        x0, y0, x1, y1 = self.boxes[0]
        w, h, cx, cy = x1 - x0, y1 - y0, (x0 + x1) / 2, (y0 + y1) / 2
        return float(len(self.boxes) * mass * ((w * w + h * h) / 12.0 + cx * cx + cy * cy))


SHAPES: dict[str, Shape] = {
    "T": Shape("T", ((-60, 0, 60, 30), (-15, 30, 15, 120))),
    "L": Shape("L", ((-40, -60, 0, 20), (-40, 20, 40, 60))),
    "Z": Shape("Z", ((-60, -40, 20, 0), (-20, 0, 60, 40))),
    "+": Shape("+", ((-60, -20, 60, 20), (-20, -60, 20, -20), (-20, 20, 20, 60))),
    "I": Shape("I", ((-20, -80, 20, 80),)),
    "smallT": Shape("smallT", ((-60, 0, 60, 40), (-20, 40, 20, 80))),
    "square": Shape("square", ((-40, -40, 40, 40),)),
}
TRAIN_SHAPES = ("T", "L", "Z", "+")
UNSEEN_SHAPES = ("I", "smallT", "square")


def get_shape(name: str) -> Shape:
    """Look up a shape by name; unknown names raise a ValueError listing the valid ones."""
    if not isinstance(name, str) or name not in SHAPES:
        raise ValueError(f"unknown shape {name!r}; valid shapes: {', '.join(SHAPES)}")
    return SHAPES[name]
