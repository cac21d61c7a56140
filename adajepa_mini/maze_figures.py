"""Figures of PointMaze for the teaching notebooks (``notebooks/07_pointmaze.py``): layouts, ball paths,
paired episode panels and the dynamics-shift demo, each on the maze drawn in world coordinates.

Same conventions as :mod:`adajepa_mini.figures`, which re-exports these functions: every one returns a
matplotlib Figure with a title and labelled axes, frozen runs blue and adapted ones red
(:func:`adajepa_mini.reports.method_colour`).
"""
from __future__ import annotations

from typing import Sequence

import matplotlib.pyplot as plt
import numpy as np

from .reports import method_colour


def _draw_maze(ax, layout: Sequence[Sequence[int]]) -> None:
    """Walls (dark) and floor (light) of a layout in world coordinates (x right, y up; 1 unit per cell)."""
    grid = np.asarray(layout)
    h, w = grid.shape
    ax.imshow(grid, cmap="Greys", vmin=0, vmax=1.4, extent=(-w / 2, w / 2, -h / 2, h / 2), origin="upper")
    ax.set(xlim=(-w / 2, w / 2), ylim=(-h / 2, h / 2), aspect="equal")


def plot_maze_layouts(named: dict[str, Sequence[Sequence[int]]], cols: int = 6,
                      title: str = "Maze layouts") -> plt.Figure:
    """A grid of layouts (walls dark), each titled by its name."""
    rows = -(-len(named) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(1.6 * cols, 1.75 * rows), squeeze=False)
    for ax in axes.flat:
        ax.set(xticks=[], yticks=[])
        ax.axis("off")
    for ax, (name, layout) in zip(axes.flat, named.items()):
        ax.axis("on")
        _draw_maze(ax, layout)
        ax.set(xticks=[], yticks=[])
        ax.set_title(name, fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_maze_paths(layout: Sequence[Sequence[int]], paths: dict[str, np.ndarray], goal: np.ndarray | None = None,
                    title: str = "Ball paths") -> plt.Figure:
    """Ball paths (states (T, >=2): x, y first) on the maze, each from its start (square); frozen blue,
    adapted red, other names in other colours; the goal (star) with its success radius if given."""
    from .envs.pointmaze import SUCCESS_DISTANCE

    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    _draw_maze(ax, layout)
    others = iter(["tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan"])
    for name, st in paths.items():
        n = name.lower()
        c = method_colour(name) if ("frozen" in n or "adapt" in n) else next(others, "black")
        ax.plot(st[:, 0], st[:, 1], ".-", color=c, ms=3, lw=1.2, label=name)
        ax.plot(*st[0, :2], "s", color=c, ms=6)
    if goal is not None:
        ax.add_patch(plt.Circle(tuple(goal[:2]), SUCCESS_DISTANCE, color="gold", alpha=0.35))
        ax.plot(*goal[:2], "*", color="gold", mec="k", ms=14, label="goal (success radius)")
    ax.set(xlabel="x (maze cells)", ylabel="y (maze cells)", title=title)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    return fig


def plot_maze_episode_panels(panels: Sequence[dict], title: str, cols: int = 3) -> plt.Figure:
    """Paired episodes side by side, as the paper's trajectory panels: per panel (a dict with ``layout``,
    ``goal``, ``paths`` {method: states (T, >=2)} and ``title``) the maze, each method's executed ball path
    from the common start (square; frozen blue, adapted red) and the goal (star, success radius)."""
    from .envs.pointmaze import SUCCESS_DISTANCE

    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 3.0 * rows + 0.5), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, panel in zip(axes.flat, panels):
        ax.axis("on")
        ax.set(xticks=[], yticks=[])
        _draw_maze(ax, panel["layout"])
        for name, st in panel["paths"].items():
            st = np.asarray(st)
            ax.plot(st[:, 0], st[:, 1], ".-", color=method_colour(name), ms=3, lw=1.3, label=name)
            ax.plot(*st[0, :2], "s", color=method_colour(name), ms=5)
        ax.add_patch(plt.Circle(tuple(panel["goal"][:2]), SUCCESS_DISTANCE, color="gold", alpha=0.35))
        ax.plot(*panel["goal"][:2], "*", color="gold", mec="k", ms=12)
        ax.set_title(panel["title"], fontsize=8)
    axes.flat[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def plot_maze_shift_demo(demo: dict) -> plt.Figure:
    """:func:`adajepa_mini.inspection.maze_shift_demo`: the paths on the maze and the speed per env step,
    with the velocity clip."""
    from .envs.pointmaze import FRAME_SKIP, TIMESTEP, VELOCITY_CLIP

    fig, (ax, sp) = plt.subplots(1, 2, figsize=(10, 4.2))
    _draw_maze(ax, demo["layout"])
    for name, st in demo["states"].items():
        line, = ax.plot(st[:, 0], st[:, 1], ".-", ms=3, lw=1.2, label=name)
        sp.plot(np.arange(len(st)) * TIMESTEP * FRAME_SKIP, np.linalg.norm(st[:, 2:4], axis=1), color=line.get_color(),
                label=name)
    ax.plot(*next(iter(demo["states"].values()))[0, :2], "ks", ms=7, label="start")
    ax.set(xlabel="x (maze cells)", ylabel="y (maze cells)", title="Same actions, different motion")
    ax.legend(fontsize=7)
    sp.axhline(VELOCITY_CLIP, color="gray", ls="--", lw=1, label="velocity clip")
    sp.set(xlabel="time (s)", ylabel="ball speed (cells/s)",
           title="Speed (each axis clipped to 5 at each step's start)")
    sp.grid(alpha=0.3)
    sp.legend(fontsize=7)
    fig.tight_layout()
    return fig
