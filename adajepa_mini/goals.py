"""Evaluation goals: start/goal pairs drawn from a held-out split (a goal is the recorded state some env steps
later along the same trajectory), and the filters on how far the block moves and turns between them.
Re-exported by :mod:`adajepa_mini.data`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .dataset_files import Split
from .envs import SHAPES, PushObjEnv, wrap_angle
from .validation import check_number


def block_motion(states: np.ndarray, offset: int) -> tuple[np.ndarray, np.ndarray]:
    """Block displacement (px) and |angle change| (rad) between t and t + offset, for every t."""
    d = np.linalg.norm(states[..., offset:, 2:4] - states[..., :-offset, 2:4], axis=-1)
    a = np.abs(wrap_angle(states[..., offset:, 4] - states[..., :-offset, 4]))
    return d, a


@dataclass
class Goal:
    """One evaluation problem: start at ``start_state``, reach ``goal_state`` (recorded, not replayed)."""

    traj: int
    t: int
    shape: str
    start_state: np.ndarray
    goal_state: np.ndarray
    goal_pixels: np.ndarray
    """the recorded clean goal frame (an evaluation env re-renders it with its own shift)"""


def _frame(split: Split, i: int, t: int) -> np.ndarray:
    if split.frames is not None:
        return np.array(split.frames[i, t])
    return PushObjEnv(shape=split.shapes[i]).render_state(split.states[i, t], clean=True)


GOAL_FILTER_RANGES = {"min_block_move": (0.0, 512.0), "min_block_turn": (0.0, math.pi)}
"""closed ranges of the goal filters: px of block displacement (at most the arena's side) and rad of wrapped
block turn (at most pi)"""


class TooFewGoals(ValueError):
    """A goal filter leaves fewer start/goal pairs than the episodes asked for."""


def goal_candidates(split: Split, offset: int = 25, shape: str | None = None, min_block_move: float = 0.0,
                    min_block_turn: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The held-out (t, t + ``offset``) segments of ``shape``'s trajectories (every shape: None) whose block
    moves at least ``min_block_move`` px AND turns at least ``min_block_turn`` rad (wrapped); returns the
    (k, 2) array of (trajectory index in ``split``, t) and the k block moves and turns."""
    if shape is not None and shape not in SHAPES:
        raise ValueError(f"unknown shape {shape!r}; valid shapes: {', '.join(SHAPES)}")
    for name, value in (("min_block_move", min_block_move), ("min_block_turn", min_block_turn)):
        check_number(name, value, *GOAL_FILTER_RANGES[name])
    steps = split.states.shape[1] - 1
    if offset > steps:
        raise ValueError(f"goal_offset {offset} is longer than the held-out trajectories' {steps} steps, so no goal "
                         f"lies {offset} steps after a start; lower --goal-offset to at most {steps} or collect "
                         f"longer trajectories (--steps)")
    trajs = np.array([i for i, s in enumerate(split.shapes) if shape is None or s == shape], int)
    if len(trajs) == 0:
        raise ValueError(f"no trajectories with shape {shape!r} in this split "
                         f"(it has {sorted(set(split.shapes))}); collect some with --shapes {shape}")
    d, a = block_motion(np.asarray(split.states[trajs]), offset)
    j, t = np.nonzero((d >= min_block_move) & (a >= min_block_turn))
    return np.stack([trajs[j], t], 1), d[j, t], a[j, t]


def goal_pool_stats(split: Split, offset: int = 25, shape: str | None = None, min_block_move: float = 0.0,
                    min_block_turn: float = 0.0) -> dict[str, Any]:
    """What a goal filter leaves of a split: candidate segments, trajectories they come from, and the
    median (and 10th percentile) block move (px) and turn (rad) over them."""
    cand, d, a = goal_candidates(split, offset, shape, min_block_move, min_block_turn)
    q = lambda x, p: round(float(np.percentile(x, p)), 3) if len(x) else None  # noqa: E731
    return {"shape": shape, "offset": offset, "min_block_move": min_block_move, "min_block_turn": min_block_turn,
            "candidates": len(cand), "trajectories": len(set(cand[:, 0].tolist())),
            "block_move_px_median": q(d, 50), "block_move_px_p10": q(d, 10),
            "block_turn_rad_median": q(a, 50), "block_turn_rad_p10": q(a, 10)}


def sample_goals(split: Split, n: int, seed: int, offset: int = 25, shape: str | None = None,
                 min_block_move: float = 0.0, min_block_turn: float = 0.0) -> list[Goal]:
    """Draw ``n`` start/goal pairs (goal = the state ``offset`` env steps later) reproducibly.

    Candidates are :func:`goal_candidates`: held-out segments of trajectories with the given shape whose
    block moves at least ``min_block_move`` px and turns at least ``min_block_turn`` rad. They are drawn
    without replacement; a filter that leaves fewer than ``n`` is refused (unfiltered, a split with fewer
    than ``n`` segments is drawn with replacement, as before).
    """
    cand, _, _ = goal_candidates(split, offset, shape, min_block_move, min_block_turn)
    filtered = min_block_move > 0 or min_block_turn > 0
    if len(cand) == 0 or (filtered and len(cand) < n):
        raise TooFewGoals(f"the goal filter (block moves >= {min_block_move:g} px and turns >= {min_block_turn:g} "
                         f"rad in {offset} env steps) leaves {len(cand)} start/goal pairs{' of shape ' + shape if shape else ''} "
                         f"(from {len(set(cand[:, 0].tolist()))} trajectories), fewer than the {n} episodes "
                         "asked for; lower the thresholds or the episodes")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(cand), n, replace=n > len(cand))
    goals = []
    for i, t in cand[pick].tolist():
        goals.append(Goal(traj=i, t=t, shape=split.shapes[i],
                          start_state=np.array(split.states[i, t]),
                          goal_state=np.array(split.states[i, t + offset]),
                          goal_pixels=_frame(split, i, t + offset)))
    return goals
