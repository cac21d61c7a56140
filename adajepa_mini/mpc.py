"""Receding-horizon MPC with a latent world model, batched over episodes.

Each MPC step: encode the last <= 3 real frames and the goal, plan H model steps (CEM or GD) from a
warm start, execute the first model step (5 env actions), check success on the true state, record the
latent prediction error of the executed chunk, and (optionally) let an adapter update the model.
A :class:`ShiftSwitch` on a problem switches a visual shift on at an MPC step (``evaluate --shift-at``).
``run_episodes`` is a generator that yields a :class:`StepEvent` after every MPC step, so notebooks
and the viewer can watch episodes as they run; :func:`collect_records` just drains it.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Iterator, Protocol, get_type_hints

import numpy as np
import torch

from .data import FRAMESKIP, Goal, proprio_from_states
from .envs import wrap_angle
from .envs.shifts import check_shift
from .planning import (CEM_RANGES, COST_MODES, GD_RANGES, PLANNERS, CEMConfig, GDConfig, LatentCost, PlanResult,
                       make_planner, warm_start)
from .validation import check_choice, check_number, range_text

MPC_RANGES = {"max_steps": (1, 1000), "alpha": (0.0, 1000.0)}
"""closed ranges of the MPC settings (the planners' own: ``planning.CEM_RANGES``, ``planning.GD_RANGES``)"""


@dataclass
class MPCConfig:
    """Receding-horizon control settings."""

    planner: str = "cem"
    """cem or gd (``evaluate`` also takes oracle: CEM on the true simulator, no world model)"""
    max_steps: int = 20
    """MPC iterations per episode (each executes 5 env actions)"""
    cost_mode: str | None = None
    """latent goal cost: last, all or staged (None: the task's, as the paper: PushT / PushObj staged, mazes all;
    see ``envs.PLANNING_OBJECTIVES``)"""
    alpha: float | None = None
    """weight of the proprio part of the latent cost (None: the task's, as the paper: 1, medium maze 0)"""
    cem: CEMConfig = field(default_factory=CEMConfig)
    """CEM sizes (200 samples, top 30, 10 iterations, horizon 5)"""
    gd: GDConfig = field(default_factory=GDConfig)
    """gradient-descent planner (Adam lr 0.1, 100 steps, horizon 5)"""

    def validate(self, prefix: str = "", planners: tuple[str, ...] = tuple(PLANNERS)) -> "MPCConfig":
        """Check every setting, the planners' included (one ValueError naming ``prefix`` + the field, e.g.
        ``mpc.cem.samples``); returns self. ``planners``: the planner names accepted."""
        check_choice(f"{prefix}planner", self.planner, planners, kind="planner")
        check_number(f"{prefix}max_steps", self.max_steps, *MPC_RANGES["max_steps"], integer=True)
        if self.cost_mode is not None:
            check_choice(f"{prefix}cost_mode", self.cost_mode, COST_MODES, kind="cost mode")
        if self.alpha is not None:
            check_number(f"{prefix}alpha", self.alpha, *MPC_RANGES["alpha"])
        for name, sub, cls, ranges in (("cem", self.cem, CEMConfig, CEM_RANGES), ("gd", self.gd, GDConfig, GD_RANGES)):
            if not isinstance(sub, cls):
                raise ValueError(f"{prefix}{name} must be a {cls.__name__}, got {sub!r}")
            for field_name, (lo, hi, lo_open) in ranges.items():
                value = getattr(sub, field_name)
                if value is not None or field_name != "action_clamp":
                    check_number(f"{prefix}{name}.{field_name}", value, lo, hi, lo_open=lo_open,
                                 integer=get_type_hints(cls)[field_name] is int)
        if self.cem.topk > self.cem.samples:
            raise ValueError(f"{prefix}cem.topk must be at most {prefix}cem.samples ({self.cem.samples}), "
                             f"got {self.cem.topk}")
        return self

    def with_objective(self, objective: tuple[str, float]) -> "MPCConfig":
        """A copy whose ``cost_mode`` / ``alpha`` left None take the task's ``objective`` (cost mode, alpha)."""
        mode, alpha = objective
        return replace(self, cost_mode=mode if self.cost_mode is None else self.cost_mode,
                       alpha=alpha if self.alpha is None else self.alpha)

    def make_planner(self):
        if self.planner == "cem":
            return make_planner("cem", **asdict(self.cem))
        if self.planner == "gd":
            return make_planner("gd", **asdict(self.gd))
        raise ValueError(f"unknown planner {self.planner!r}; valid planners: cem, gd")

    @property
    def horizon(self) -> int:
        return self.cem.horizon if self.planner == "cem" else self.gd.horizon


@dataclass
class ShiftSwitch:
    """A visual shift that switches on during an episode (``evaluate --shift-at``, the viewer's Shift now).

    The camera changes for the observation and the goal alike: MPC step ``at`` is the first to plan on a
    shifted observation *and* a shifted goal frame. The env switches (``PushObjEnv.set_shift``) just before
    step ``at - 1`` executes its chunk, so the frame that chunk returns is the first shifted one, and the
    goal frame is re-rendered from the goal state under the shift right after it (the frames of the
    history before it stay as they were seen). ``at`` 0 switches before the reset: the same episode as an
    env built with the shift. Only PushObj has visual shifts.
    """

    at: int
    """the first MPC step that plans on shifted frames (>= 0)"""
    shift: str | None
    """the shift switched on (``envs.SHIFTS``; None switches the camera back to clean)"""
    level: float | None = None
    """its ``shift_level`` (None: the paper's level)"""

    def check(self, max_steps: int | None = None) -> "ShiftSwitch":
        """Check the step (in [0, max_steps - 1] when given), the shift and its level; returns self."""
        hi = None if max_steps is None else max_steps - 1
        why = "" if hi is None else f" (the MPC steps of an episode of max_steps {max_steps})"
        try:
            self.at = check_number("shift_at", self.at, 0, hi, integer=True)
        except ValueError:
            raise ValueError(f"shift_at must be an integer in {range_text(0, hi)}{why}, got {self.at!r}") from None
        self.level = check_shift(self.shift, self.level)
        return self


@dataclass
class Problem:
    """One episode to solve: which seed/index it belongs to, the goal and the env to run it in."""

    seed: int
    index: int
    goal: Goal
    env: Any
    """a PushObjEnv or PointMazeEnv (``envs.goal_env.GoalEnv``), reset to the start with the goal set"""
    switch: ShiftSwitch | None = None
    """a visual shift that switches on at an MPC step (PushObj only). ``run_episodes`` reads it at every
    step, so a caller may set it between two steps of a running episode (the viewer does)."""


@dataclass
class StepRecord:
    """What happened in one MPC step of one episode."""

    step: int
    plan_ms: float
    """planning wall time of the batch divided by the episodes in it"""
    pred_error: float
    """latent MSE between the predicted and the observed latent after the executed chunk"""
    plan_cost: float
    success: bool
    state: list[float]
    """true state after the chunk (7-D PushObj, 4-D PointMaze)"""
    adapt: dict[str, Any] | None = None
    """adaptation record (loss before/after, ms, skipped) when an adapter runs"""


@dataclass
class EpisodeRecord:
    """A finished (or running) episode."""

    seed: int
    index: int
    shape: str
    start_state: list[float]
    goal_state: list[float]
    success: bool = False
    mpc_steps: int = 0
    steps: list[StepRecord] = field(default_factory=list)

    def distances(self) -> dict[str, float]:
        """Final and minimum position error (agent+block, px) and final angle error (rad); for PointMaze
        (4-D states) the final and minimum ball position error."""
        g = np.array(self.goal_state)
        st = np.array([s.state for s in self.steps]) if self.steps else np.array([self.start_state])
        if len(g) == 4:
            ball = np.linalg.norm(st[:, :2] - g[:2], axis=1)
            return {"final_pos_err": float(ball[-1]), "min_pos_err": float(ball.min())}
        pos = np.linalg.norm(st[:, :4] - g[:4], axis=1)
        block = np.linalg.norm(st[:, 2:4] - g[2:4], axis=1)
        ang = np.abs(wrap_angle(st[:, 4] - g[4]))
        return {"final_pos_err": float(pos[-1]), "min_pos_err": float(pos.min()),
                "final_block_err": float(block[-1]), "min_block_err": float(block.min()),
                "final_angle_err": float(ang[-1])}

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(self.distances())
        return d


@dataclass
class StepEvent:
    """Yielded after every MPC step of a batch: the live episodes and what the planner imagined."""

    step: int
    episodes: list[EpisodeRecord]
    """records of the episodes planned in this step (same order as the rows below)"""
    plan: PlanResult
    imagined: torch.Tensor
    """(E, H+1, obs_dim) predicted latents of the chosen plans"""
    observations: list[dict[str, np.ndarray]]
    """the observation each episode received after its chunk"""
    goal_pixels: list[np.ndarray]


class AdapterHook(Protocol):
    """What ``run_episodes`` needs of a test-time adapter (e.g. :class:`adajepa_mini.adaptation.Adapter`)."""

    def model_for(self, episode_ids: list[int]) -> Any: ...
    def observe(self, episode_ids: list[int], transitions: list[dict]) -> list[dict]: ...
    # optional: start(episode_ids, frames), called once before the first plan with each episode's first
    # observation and goal frame, (2, H, W, 3)


@dataclass
class LiveEpisode:
    """A running episode: its record, the recent observations and actions, the goal and the planner's state."""

    problem: Problem
    record: EpisodeRecord
    pixels: list[np.ndarray]
    proprio: list[np.ndarray]
    actions: list[torch.Tensor]
    goal_pixels: np.ndarray
    goal_proprio: np.ndarray
    generator: torch.Generator
    warm: torch.Tensor | None = None
    done: bool = False


def episode_generator(seed: int, index: int) -> torch.Generator:
    """The per-episode RNG of the planner (batched and one-by-one planning draw the same noise)."""
    return torch.Generator().manual_seed(int(np.random.SeedSequence([seed, index, 17]).generate_state(1)[0]))


def switch_shift(p: Problem) -> None:
    """Switch the problem's env to its :attr:`Problem.switch` shift (a ValueError for an env without visual
    shifts, e.g. PointMaze)."""
    if not hasattr(p.env, "set_shift"):
        raise ValueError(f"shift_at: {type(p.env).__name__} has no visual shift to switch on (only PushObj has "
                         "visual shifts)")
    p.env.set_shift(p.switch.shift, p.switch.level)


def switches_at(p: Problem, step: int) -> bool:
    """Whether the problem's shift switches on at MPC step ``step`` (see :class:`ShiftSwitch`)."""
    return p.switch is not None and p.switch.at == step


def start_episode(p: Problem) -> LiveEpisode:
    """Reset the problem's env to its start (seeded by seed and index) and open the episode's record; a
    :attr:`Problem.switch` at step 0 switches the shift on first."""
    if p.switch is not None:
        p.switch.check()
        if p.switch.at == 0 or not hasattr(p.env, "set_shift"):
            switch_shift(p)  # at 0: before the reset; an env without visual shifts: refused now, not at step at
    env_seed = int(np.random.SeedSequence([p.seed, p.index]).generate_state(1)[0])
    obs, info = p.env.reset(seed=env_seed, options={"state": p.goal.start_state, "goal_state": p.goal.goal_state})
    rec = EpisodeRecord(seed=p.seed, index=p.index, shape=p.goal.shape, start_state=p.goal.start_state.tolist(),
                        goal_state=p.goal.goal_state.tolist())
    goal = p.goal.goal_state
    return LiveEpisode(problem=p, record=rec, pixels=[obs["pixels"]], proprio=[obs["proprio"]], actions=[],
                 goal_pixels=p.env.render_state(goal), goal_proprio=proprio_from_states(goal),
                 generator=episode_generator(p.seed, p.index))


def _stack(model: Any, live: list[LiveEpisode], device: torch.device):
    """Latent histories (E, h, D), executed actions (E, h-1, A) and goal latents (E, D)."""
    pix = torch.from_numpy(np.stack([np.stack(e.pixels) for e in live])).to(device)
    prop = torch.from_numpy(np.stack([np.stack(e.proprio) for e in live])).to(device)
    z_hist = model.encode(pix, prop)
    a_hist = torch.stack([torch.stack(e.actions) if e.actions else torch.zeros(0, model.action_dim) for e in live]).to(device)
    goal_pix = torch.from_numpy(np.stack([e.goal_pixels for e in live])).to(device)
    goal_prop = torch.from_numpy(np.stack([e.goal_proprio for e in live])).to(device)
    return z_hist, a_hist, model.encode(goal_pix, goal_prop)


def run_episodes(model: Any, problems: list[Problem], cfg: MPCConfig, adapter: AdapterHook | None = None,
                 stop: Any = None) -> Iterator[StepEvent]:
    """Run the problems' episodes together (their plans are batched); yield after every MPC step.

    ``model`` is the (frozen, eval-mode) world model; with an ``adapter``, planning uses
    ``adapter.model_for(ids)`` and every executed transition is passed to ``adapter.observe``.
    ``stop`` (optional, e.g. a ``threading.Event``) ends the episodes early when set. A problem's
    :attr:`Problem.switch` switches its env's visual shift on at that MPC step, goal frame included.
    """
    planner = cfg.validate().make_planner()
    if problems:  # cost_mode / alpha left None: the task's objective (all problems of a batch share the env)
        cfg = cfg.with_objective(problems[0].env.planning_objective())
    device = next(model.parameters()).device
    history = model.cfg.history
    live = [start_episode(p) for p in problems]
    H = cfg.horizon
    if adapter is not None and hasattr(adapter, "start"):
        adapter.start(list(range(len(live))), [np.stack([e.pixels[0], e.goal_pixels]) for e in live])
    for t in range(cfg.max_steps):
        active = [i for i, e in enumerate(live) if not e.done]
        if not active or (stop is not None and stop.is_set()):
            break
        eps = [live[i] for i in active]
        m = adapter.model_for(active) if adapter is not None else model
        with torch.no_grad():
            z_hist, a_hist, z_goal = _stack(m, eps, device)
        init = torch.stack([e.warm if e.warm is not None else torch.zeros(H, model.action_dim) for e in eps]).to(device)
        cost = LatentCost(model.visual_dim, mode=cfg.cost_mode, alpha=cfg.alpha).at_step(t)
        t0 = time.perf_counter()
        plan = planner.plan(m, z_hist, a_hist, z_goal, init, generators=[e.generator for e in eps], cost_fn=cost)
        plan_ms = 1000 * (time.perf_counter() - t0) / len(eps)
        with torch.no_grad():
            imagined = m.rollout(z_hist, a_hist, plan.actions)
            raw = model.denormalize_actions(plan.actions[:, 0]).reshape(len(eps), FRAMESKIP, 2).clamp(-1, 1)
            executed = model.normalize_actions(raw.reshape(len(eps), -1))
        observations, transitions = [], []
        for k, e in enumerate(eps):
            shifting = switches_at(e.problem, t + 1)  # this chunk's frame is the first step t + 1 plans on
            if shifting:
                switch_shift(e.problem)
            for a in raw[k].cpu().numpy():
                obs, _, _, _, info = e.problem.env.step(a)
            if shifting:  # the camera changes for the goal too
                e.goal_pixels = e.problem.env.render_state(e.problem.goal.goal_state)
            observations.append(obs)
            transitions.append({"pixels": (e.pixels[-1], obs["pixels"]), "proprio": (e.proprio[-1], obs["proprio"]),
                                "action": executed[k].cpu()})
            e.pixels = (e.pixels + [obs["pixels"]])[-history:]
            e.proprio = (e.proprio + [obs["proprio"]])[-history:]
            e.actions = (e.actions + [executed[k].cpu()])[-(history - 1):] if history > 1 else []
            e.warm = warm_start(plan.actions[k:k + 1])[0].cpu()
            ok = bool(info["is_success"])  # the env's success on the true state (its goal was set at reset)
            e.record.steps.append(StepRecord(step=t, plan_ms=round(plan_ms, 3), pred_error=0.0,
                                             plan_cost=float(plan.cost[k]), success=ok,
                                             state=info["state"].tolist()))
            e.record.mpc_steps = t + 1
            e.record.success = ok
            e.done = ok or t + 1 >= cfg.max_steps
        with torch.no_grad():  # prediction error of the executed chunk (before any adaptation)
            z_next = m.encode(torch.from_numpy(np.stack([o["pixels"] for o in observations])).to(device),
                              torch.from_numpy(np.stack([o["proprio"] for o in observations])).to(device))
            err = ((imagined[:, 1] - z_next) ** 2).mean(-1).cpu()
        for k, e in enumerate(eps):
            e.record.steps[-1].pred_error = float(err[k])
        if adapter is not None:
            for e, rec in zip(eps, adapter.observe(active, transitions)):
                e.record.steps[-1].adapt = rec
        yield StepEvent(step=t, episodes=[e.record for e in eps], plan=plan, imagined=imagined,
                        observations=observations, goal_pixels=[e.goal_pixels for e in eps])


def collect_records(model: Any, problems: list[Problem], cfg: MPCConfig, adapter: AdapterHook | None = None
                    ) -> list[EpisodeRecord]:
    """Run the episodes to the end and return their records (in the problems' order)."""
    records = {}
    for ev in run_episodes(model, problems, cfg, adapter):
        for r in ev.episodes:
            records[(r.seed, r.index)] = r
    return [records[(p.seed, p.index)] for p in problems if (p.seed, p.index) in records]
