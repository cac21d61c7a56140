"""Evaluation harness: fixed start/goal pairs per seed, batched MPC episodes, their statistics; JSON + plot.

``python -m adajepa_mini evaluate --checkpoint CKPT --shape T --planner cem --episodes 50 --seeds 0,1,2``.
Goals come from :func:`adajepa_mini.data.sample_goals` on the held-out split, fixed by the seed, so
frozen and adaptive runs (and the simulator oracle) face identical problems.
"""
from __future__ import annotations

import math
import statistics
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from tqdm.auto import tqdm

from .checkpoint import load_checkpoint
from .data import load_goal_split, sample_goals
from .envs import PushObjEnv, get_shape, success, wrap_angle
from .envs.shifts import check_shift
from .mpc import EpisodeRecord, MPCConfig, Problem, StepEvent, run_episodes
from .oracle import OracleConfig, run_oracle
from .reports import save_cumulative_plot
from .shipped import default_goal_source
from .storage import atomic_write_json

PLANNERS = ("cem", "gd", "oracle")


@dataclass
class EvalConfig:
    """Arguments of ``python -m adajepa_mini evaluate``."""

    checkpoint: str | None
    """world-model checkpoint (not needed for the oracle)"""
    data: str | None = None
    """dataset whose test split provides the goals (default: the checkpoint's training data)"""
    env: str = "pushobj"
    """environment family"""
    shape: str = "T"
    """block shape of the evaluation episodes"""
    shift: str | None = None
    """visual shift of the evaluation env"""
    shift_level: float | None = None
    """shift strength (None: the paper's level)"""
    planner: str = "cem"
    """cem, gd or oracle (CEM on the true simulator)"""
    episodes: int = 50
    """episodes per seed"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """evaluation seeds (each fixes its own start/goal pairs); tune on seeds >= 100"""
    max_steps: int = 20
    """MPC iterations per episode"""
    batch: int = 50
    """episodes planned together in one batch"""
    goal_offset: int = 25
    """env steps between start and goal along the held-out trajectory"""
    cost_mode: str = "staged"
    """latent cost mode"""
    alpha: float = 1.0
    """proprio weight of the latent cost"""
    out: str | None = None
    """output JSON path (a PNG of cumulative success is written beside it)"""

    def validate(self) -> None:
        if self.env != "pushobj":
            raise ValueError(f"unknown env {self.env!r}; valid envs: pushobj")
        get_shape(self.shape)
        check_shift(self.shift, self.shift_level)
        if self.planner not in PLANNERS:
            raise ValueError(f"unknown planner {self.planner!r}; valid planners: {', '.join(PLANNERS)}")
        if self.planner != "oracle" and not self.checkpoint:
            raise ValueError("a --checkpoint is needed for the cem and gd planners")
        if self.episodes < 1 or self.max_steps < 1 or self.batch < 1:
            raise ValueError("episodes, max_steps and batch must be >= 1")


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval for k successes out of n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def make_problems(cfg: EvalConfig, data: str) -> list[Problem]:
    """The evaluation episodes for every seed (start/goal pairs fixed by the seed)."""
    test = load_goal_split(data)
    problems = []
    for seed in cfg.seeds:
        for i, g in enumerate(sample_goals(test, cfg.episodes, seed=seed, offset=cfg.goal_offset, shape=cfg.shape)):
            env = PushObjEnv(shape=g.shape, shift=cfg.shift, shift_level=cfg.shift_level)
            problems.append(Problem(seed=seed, index=i, goal=g, env=env))
    return problems


def iterate_evaluation(model: Any, problems: list[Problem], mpc: MPCConfig, batch: int,
                       adapter_factory: Any = None) -> Iterator[StepEvent]:
    """Yield every MPC step of every batch of episodes (the viewer and notebooks stream from this)."""
    for i in range(0, len(problems), batch):
        chunk = problems[i:i + batch]
        adapter = adapter_factory(model, len(chunk)) if adapter_factory else None
        yield from run_episodes(model, chunk, mpc, adapter)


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
        out[f"{key}_median"] = float(np.median([d[key] for d in dists]))
    return out


def goal_statistics(problems: list[Problem]) -> dict[str, float]:
    """How far the goals are: block displacement (px), block turn (rad) and agent displacement (px)."""
    st = np.array([p.goal.start_state for p in problems])
    gl = np.array([p.goal.goal_state for p in problems])
    block = np.linalg.norm(gl[:, 2:4] - st[:, 2:4], axis=1)
    turn = np.abs(wrap_angle(gl[:, 4] - st[:, 4]))
    agent = np.linalg.norm(gl[:, :2] - st[:, :2], axis=1)
    q = lambda x, p: round(float(np.percentile(x, p)), 3)  # noqa: E731
    return {"block_move_px_median": q(block, 50), "block_move_px_p90": q(block, 90),
            "block_turn_rad_median": q(turn, 50), "block_turn_rad_p90": q(turn, 90),
            "agent_move_px_median": q(agent, 50), "agent_move_px_p90": q(agent, 90),
            "start_pos_err_median": q(np.linalg.norm(gl[:, :4] - st[:, :4], axis=1), 50)}


def cumulative_success(records: list[EpisodeRecord], max_steps: int) -> np.ndarray:
    """Fraction of episodes solved by MPC step 1..max_steps."""
    first = np.array([r.mpc_steps if r.success else max_steps + 1 for r in records])
    return np.array([(first <= t).mean() for t in range(1, max_steps + 1)])


def evaluate(cfg: EvalConfig, model: Any = None, adapter_factory: Any = None, label: str | None = None,
             progress: bool = True, extra_config: dict | None = None) -> dict[str, Any]:
    """Run the evaluation; returns the result dict (also written to ``cfg.out`` with a PNG beside it)."""
    cfg.validate()
    label = label or ("oracle" if cfg.planner == "oracle" else "frozen")
    t0 = time.perf_counter()
    payload = None
    if cfg.planner != "oracle" and model is None:
        model, payload = load_checkpoint(cfg.checkpoint)
    data = cfg.data or default_goal_source(cfg.checkpoint, payload)
    if data is None:
        raise ValueError("--data is needed to draw goals (no checkpoint to take it from)")
    problems = make_problems(cfg, data)
    bar = tqdm(total=len(problems), desc=f"evaluate {label}", unit="ep", disable=not progress)
    if cfg.planner == "oracle":
        records = []
        for p in problems:
            records += run_oracle([p], OracleConfig(max_steps=cfg.max_steps))
            bar.update(1)
            bar.set_postfix(success=f"{np.mean([r.success for r in records]):.2f}")
    else:
        mpc = MPCConfig(planner=cfg.planner, max_steps=cfg.max_steps, cost_mode=cfg.cost_mode, alpha=cfg.alpha)
        done: dict[tuple[int, int], EpisodeRecord] = {}
        for ev in iterate_evaluation(model, problems, mpc, cfg.batch, adapter_factory):
            for r in ev.episodes:
                if (r.success or r.mpc_steps >= cfg.max_steps) and (r.seed, r.index) not in done:
                    done[(r.seed, r.index)] = r
                    bar.update(1)
            bar.set_postfix(step=ev.step, success=f"{np.mean([r.success for r in done.values()] or [0]):.2f}")
        records = [done[(p.seed, p.index)] for p in problems]
    bar.close()
    noop = float(np.mean([bool(success(p.goal.start_state, p.goal.goal_state)) for p in problems]))
    result = {"label": label, **summarise(records, cfg.seeds), "noop_success_rate": noop,
              "goal_stats": goal_statistics(problems),
              "wall_s": round(time.perf_counter() - t0, 1),
              "cumulative_success": cumulative_success(records, cfg.max_steps).tolist(),
              "config": {**asdict(cfg), **(extra_config or {})},
              "episodes": [r.to_dict() for r in records]}
    if cfg.out:
        out = Path(cfg.out)
        atomic_write_json(out, result, digits=6, indent=1)
        save_cumulative_plot({label: np.array(result["cumulative_success"])}, out.with_suffix(".png"),
                             f"{cfg.shape}{' / ' + cfg.shift if cfg.shift else ''}, {cfg.planner.upper()}")
    return result
