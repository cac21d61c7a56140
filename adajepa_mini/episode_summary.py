"""Summaries of evaluation episodes: success over seeds with its Wilson interval, timings, distances, how far
the goals are, and cumulative success by MPC step. Re-exported by :mod:`adajepa_mini.evaluation`."""
from __future__ import annotations

import math
import statistics
from typing import Any

import numpy as np

from .envs import wrap_angle
from .mpc import EpisodeRecord, Problem


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval for k successes out of n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def _update_fraction(records: list[EpisodeRecord]) -> float:
    """Fraction of adaptation opportunities (MPC steps with an adapter) that changed the weights."""
    recs = [st.adapt for r in records for st in r.steps if st.adapt]
    return float(np.mean([bool(a.get("updated")) for a in recs])) if recs else 0.0


def summarise(records: list[EpisodeRecord], seeds: tuple[int, ...]) -> dict[str, Any]:
    """Success rate (mean over seeds), its std over seeds, per-seed rates, Wilson 95% CI, timings."""
    per_seed = {str(s): float(np.mean([r.success for r in records if r.seed == s])) for s in seeds}
    k, n = sum(r.success for r in records), len(records)
    plan_ms = [st.plan_ms for r in records for st in r.steps]
    adapt_ms = [st.adapt["adapt_ms"] for r in records for st in r.steps if st.adapt]
    out = {"success_rate": float(np.mean(list(per_seed.values()))),
           "success_std": float(np.std(list(per_seed.values()))), "per_seed": per_seed,
           "success_ci95": list(wilson_interval(k, n)), "successes": int(k), "n_episodes": n,
           "plan_ms_median": float(statistics.median(plan_ms)) if plan_ms else 0.0,
           "adapt_ms_median": float(statistics.median(adapt_ms)) if adapt_ms else 0.0,
           "adapt_skips": int(sum(st.adapt.get("skipped", False) for r in records for st in r.steps if st.adapt)),
           "adapt_update_fraction": _update_fraction(records)}
    dists = [r.distances() for r in records]
    for key in ("final_pos_err", "min_pos_err", "final_block_err", "final_angle_err"):
        if key in dists[0]:
            out[f"{key}_median"] = float(np.median([d[key] for d in dists]))
    return out


def goal_statistics(problems: list[Problem]) -> dict[str, float]:
    """How far the goals are: block displacement (px), block turn (rad) and agent displacement (px); for
    PointMaze the ball's straight-line distance to the goal."""
    st = np.array([p.goal.start_state for p in problems])
    gl = np.array([p.goal.goal_state for p in problems])
    if st.shape[1] == 4:
        d = np.linalg.norm(gl[:, :2] - st[:, :2], axis=1)
        return {"ball_move_median": round(float(np.median(d)), 3), "ball_move_p90": round(float(np.percentile(d, 90)), 3)}
    block = np.linalg.norm(gl[:, 2:4] - st[:, 2:4], axis=1)
    turn = np.abs(wrap_angle(gl[:, 4] - st[:, 4]))
    agent = np.linalg.norm(gl[:, :2] - st[:, :2], axis=1)
    q = lambda x, p: round(float(np.percentile(x, p)), 3)  # noqa: E731
    return {"block_move_px_median": q(block, 50), "block_move_px_p90": q(block, 90),
            "block_turn_rad_median": q(turn, 50), "block_turn_rad_p90": q(turn, 90),
            "agent_move_px_median": q(agent, 50), "agent_move_px_p90": q(agent, 90),
            "start_pos_err_median": q(np.linalg.norm(gl[:, :4] - st[:, :4], axis=1), 50)}


def cumulative_success(records: list[EpisodeRecord] | list[dict], max_steps: int) -> np.ndarray:
    """Fraction of episodes solved by MPC step 1..max_steps (episode records, or their JSON dicts)."""
    rows = [(r["success"], r["mpc_steps"]) if isinstance(r, dict) else (r.success, r.mpc_steps) for r in records]
    first = np.array([steps if success else max_steps + 1 for success, steps in rows])
    return np.array([(first <= t).mean() for t in range(1, max_steps + 1)])
