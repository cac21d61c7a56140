"""The task's ceiling: the same receding-horizon loop, planning with CEM on the TRUE simulator.

It plans on the true state with a state-space cost, the minimum over the chunk ends of the horizon, so
it shows whether the goals can be reached within the MPC budget at all. PushObj: position error / 20 px +
angle error / (pi/9). PointMaze: the ball's distance to the goal / the success distance 0.5, measured
along the shortest path around the walls (``maze_cost="geodesic"``, :class:`~.envs.layouts.PathDistance`)
or in a straight line (``"straight"``: it runs into walls between start and goal, 79.3% on the medium
maze against 98% on the open held-out layouts). (Restoring a pymunk state loses contact caches, so
imagined and real rollouts still differ a little, as they would for any model.)
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .envs import PushObjEnv, wrap_angle
from .data import FRAMESKIP
from .mpc import EpisodeRecord, Problem, StepRecord, start_episode


@dataclass
class OracleConfig:
    """Simulator-CEM sizes (fewer samples than the latent planner: the simulator is exact)."""

    samples: int = 48
    """action sequences per iteration"""
    topk: int = 6
    """elites"""
    iterations: int = 3
    """CEM iterations"""
    horizon: int = 5
    """model steps (x 5 env steps)"""
    init_std: float = 0.3
    """initial std of the raw actions"""
    max_steps: int = 20
    """MPC iterations"""
    maze_cost: str = "geodesic"
    """PointMaze distance to the goal: geodesic (shortest path around the walls) or straight (walls ignored)"""


MAZE_COSTS = ("geodesic", "straight")


def state_cost(states: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Success-shaped cost of (..., 7) PushObj states: pos error / 20 + angle error / (pi / 9)."""
    pos = np.linalg.norm(states[..., :4] - goal[:4], axis=-1)
    ang = np.abs(wrap_angle(states[..., 4] - goal[4]))
    return pos / 20.0 + ang / (math.pi / 9)


def goal_cost(p: Problem, maze_cost: str = "geodesic") -> Callable[[np.ndarray], np.ndarray]:
    """The oracle's cost of (..., state) arrays for problem ``p``: :func:`state_cost` for PushObj; for
    PointMaze the ball's distance to the goal (``maze_cost``: geodesic or straight) / the success distance."""
    goal = p.goal.goal_state
    if len(goal) != 4:
        return lambda states: state_cost(states, goal)
    from .envs.layouts import PathDistance
    from .envs.pointmaze import SUCCESS_DISTANCE
    if maze_cost not in MAZE_COSTS:
        raise ValueError(f"maze_cost: unknown {maze_cost!r}; valid: {', '.join(MAZE_COSTS)}")
    if maze_cost == "straight":
        return lambda states: np.linalg.norm(states[..., :2] - goal[:2], axis=-1) / SUCCESS_DISTANCE
    distance = PathDistance(p.env.layout, goal[:2])
    return lambda states: distance(states) / SUCCESS_DISTANCE


def plan_on_simulator(sim: Any, state: np.ndarray, cost: Callable[[np.ndarray], np.ndarray], mean: np.ndarray,
                      cfg: OracleConfig, rng: np.random.Generator) -> np.ndarray:
    """CEM over raw action sequences (H*5, 2) simulated from ``state``; returns the new mean."""
    std = np.full_like(mean, cfg.init_std)
    for _ in range(cfg.iterations):
        seqs = np.clip(mean + std * rng.standard_normal((cfg.samples,) + mean.shape), -1, 1)
        seqs[0] = np.clip(mean, -1, 1)
        costs = np.empty(cfg.samples)
        for i, seq in enumerate(seqs):
            sim.set_state(state)
            ends = []
            for j, a in enumerate(seq):
                sim.simulate(a)
                if (j + 1) % FRAMESKIP == 0:
                    ends.append(sim.get_state())
            costs[i] = cost(np.array(ends)).min()
        elite = seqs[np.argsort(costs)[:cfg.topk]]
        mean, std = elite.mean(0), elite.std(0) + 1e-3
    return mean


def simulator(p: Problem) -> Any:
    """A second env with the problem's physics to plan in: PushObj of the goal's shape and the problem env's
    physics options (the visual shift does not change the physics), or PointMaze of the problem's layout,
    mass and damping."""
    if len(p.goal.goal_state) == 4:
        from .envs.pointmaze import PointMazeEnv
        return PointMazeEnv(maze=p.env.layout, mass_scale=p.env.mass_scale, damping_scale=p.env.damping_scale)
    return PushObjEnv(shape=p.goal.shape, **p.env.physics)


def run_oracle(problems: list[Problem], cfg: OracleConfig) -> list[EpisodeRecord]:
    """Solve each problem with simulator-CEM MPC; success checked after every executed chunk."""
    out = []
    for p in problems:
        live = start_episode(p)
        sim = simulator(p)
        cost = goal_cost(p, cfg.maze_cost)
        rng = np.random.default_rng([p.seed, p.index, 99])
        mean = np.zeros((cfg.horizon * FRAMESKIP, 2))
        for t in range(cfg.max_steps):
            t0 = time.perf_counter()
            state = p.env.get_state()
            mean = plan_on_simulator(sim, state, cost, mean, cfg, rng)
            ms = 1000 * (time.perf_counter() - t0)
            for a in mean[:FRAMESKIP]:
                p.env.simulate(a)
            st = p.env.get_state()
            ok = bool(p.env.success(st, p.goal.goal_state))
            live.record.steps.append(StepRecord(step=t, plan_ms=round(ms, 2), pred_error=0.0,
                                                plan_cost=float(cost(st)),
                                                success=ok, state=st.tolist()))
            live.record.mpc_steps, live.record.success = t + 1, ok
            mean = np.concatenate([mean[FRAMESKIP:], np.zeros((FRAMESKIP, 2))])
            if ok:
                break
        out.append(live.record)
    return out
