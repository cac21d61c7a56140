"""PointMaze exploration data: a smooth random force policy and trajectory roll-outs.

Roll-outs come in the array layout of PushObj datasets (:mod:`adajepa_mini.dataset_files`), with the
4-D PointMaze state: ``states`` (N, T+1, 4) float64 (x, y, vx, vy), ``actions`` (N, T, 2) float32,
``frames`` (N, T+1, H, W, 3) uint8 and ``contacts`` (N, T) uint8 (physics steps of 5 with the ball on a
wall), plus ``layout_index`` (N,): which of the given layouts each trajectory ran in (round-robin, so a
collection over several layouts is balanced). Each trajectory starts from the env's random reset (a
random open cell, at rest) and is deterministic in (seed, trajectory index); the roll-out loop and the
trajectory seeds are PushObj's (:func:`adajepa_mini.data.rollout`, :func:`adajepa_mini.data.trajectory_seed`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from tqdm.auto import tqdm

from .data import ARRAYS, rollout, trajectory_seed
from .envs.layouts import Layout
from .envs.pointmaze import PointMazeEnv
from .validation import check_number

MAZE_POLICY_RANGES = {"std": (0.0, 1.0), "correlation": (0.0, 1.0)}
"""closed ranges of the maze exploration policy's knobs"""


@dataclass
class MazePolicyConfig:
    """Smooth random forces: an AR(1) process per axis, clipped to the action space [-1, 1]."""

    std: float = 0.8
    """stationary std of each action component before clipping (1 = full force)"""
    correlation: float = 0.8
    """lag-one correlation of the actions (0.8: a new direction about every 5 steps, 0.25 s; on the
    medium maze 100 steps then visit about 8 cells with the ball on a wall in half the steps)"""

    def validate(self) -> None:
        """Check every knob against :data:`MAZE_POLICY_RANGES` (one ValueError naming it)."""
        for name, (lo, hi) in MAZE_POLICY_RANGES.items():
            check_number(f"policy.{name}", getattr(self, name), lo, hi)


class MazeExplorationPolicy:
    """a_t = rho a_{t-1} + sqrt(1 - rho^2) std eps_t, clipped to [-1, 1]; the first action is drawn
    from the stationary distribution."""

    def __init__(self, cfg: MazePolicyConfig, rng: np.random.Generator):
        cfg.validate()
        self.cfg, self.rng = cfg, rng
        self.latent = rng.normal(0.0, cfg.std, 2)

    def __call__(self, state: np.ndarray | None = None) -> np.ndarray:
        rho = self.cfg.correlation
        action = np.clip(self.latent, -1.0, 1.0).astype(np.float32)
        self.latent = rho * self.latent + self.rng.normal(0.0, self.cfg.std * math.sqrt(1 - rho * rho), 2)
        return action


def collect_maze_rollouts(layouts: Sequence[Layout], trajectories: int, steps: int, seed: int = 0,
                          image_size: int = 64, mass_scale: float = 1.0, damping_scale: float = 1.0,
                          policy: MazePolicyConfig | None = None, progress: bool = True) -> dict[str, np.ndarray]:
    """Roll out ``trajectories`` exploration trajectories of ``steps`` steps, round-robin over
    ``layouts``; returns the arrays named in the module docstring."""
    trajectories = check_number("trajectories", trajectories, 1, 100_000, integer=True)
    steps = check_number("steps", steps, 1, 10_000, integer=True)
    policy = MazePolicyConfig() if policy is None else policy
    policy.validate()
    if isinstance(layouts, str) or not len(layouts):
        raise ValueError(f"layouts must be a non-empty list of layouts, got {layouts!r}")
    envs = [PointMazeEnv(maze=layout, mass_scale=mass_scale, damping_scale=damping_scale, image_size=image_size)
            for layout in layouts]
    runs, index = [], np.arange(trajectories) % len(envs)
    for i in tqdm(range(trajectories), desc="collect pointmaze", unit="traj", disable=not progress):
        s = trajectory_seed(seed, i)
        policy_rng = np.random.default_rng([s, 1])  # a stream apart from the env's reset draws
        runs.append(rollout(envs[index[i]], MazeExplorationPolicy(policy, policy_rng), steps, s))
    out = {name: np.stack([r[k] for r in runs]) for k, name in enumerate(ARRAYS)}
    out["layout_index"] = index
    return out
