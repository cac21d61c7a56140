"""MPC planners over a latent world model: latent goal costs, CEM and gradient-descent planners.

Planners work in *normalised* action space (the zero action is the data mean) and plan E episodes
in one batch. The model is duck-typed: it needs ``obs_dim``, ``visual_dim`` and
``rollout(z_hist, a_hist, actions) -> (B, H+1, obs_dim)`` (current latent first, then the H predicted
latents; CEM passes one history row per episode for its E x N candidate rows, episode-major), optionally
``rollout_from(z_hist, a_hist) -> (actions -> rollout)`` to do the action-independent work once, and
``action_dim`` when a plan starts with neither an action history nor an initial plan.
Planners never build gradients for model parameters and never change the model (put it in eval mode
yourself if it has dropout or BatchNorm).
"""
from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, fields, replace
from typing import Any, Callable, Iterator, Protocol, Sequence

import torch
from torch import Tensor

COST_MODES = ("last", "all", "staged")
STAGED_SWITCH_STEP = 5  # `staged` uses `last` for MPC iterations 0..4, then `all`

CostFn = Callable[[Tensor, Tensor], Tensor]
"""Maps (z_pred (B, H+1, obs_dim), z_goal (B or 1, obs_dim)) to a per-sequence cost (B,)."""


# ----------------------------------------------------------------------------------------------
# Objective
# ----------------------------------------------------------------------------------------------
def resolve_cost_mode(mode: str, mpc_step: int | None = None) -> str:
    """Return `last` or `all`: `staged` becomes `last` for MPC steps < 5 and `all` from step 5."""
    if mode not in COST_MODES:
        raise ValueError(f"unknown cost mode {mode!r}; valid choices: {', '.join(COST_MODES)}")
    if mode != "staged":
        return mode
    if mpc_step is None:
        raise ValueError("cost mode 'staged' needs the MPC iteration (mpc_step)")
    return "last" if mpc_step < STAGED_SWITCH_STEP else "all"


def frame_weights(n_frames: int, device: torch.device | None = None,
                  dtype: torch.dtype = torch.float32) -> Tensor:
    """Weights 2^t / sum_s 2^s for t = 0..n_frames-1 (for 6 frames: 2^t / 63)."""
    w = 2.0 ** torch.arange(n_frames, device=device, dtype=dtype)
    return w / w.sum()


def frame_cost(z: Tensor, z_goal: Tensor, visual_dim: int, alpha: float) -> Tensor:
    """Per-frame cost MSE(visual) + alpha * MSE(proprio); z (B, T, D), z_goal (B or 1, D) -> (B, T)."""
    diff = (z - z_goal.unsqueeze(1)) ** 2
    cost = diff[..., :visual_dim].mean(-1)
    if z.shape[-1] > visual_dim:
        cost = cost + alpha * diff[..., visual_dim:].mean(-1)
    return cost


def latent_cost(z_pred: Tensor, z_goal: Tensor, visual_dim: int, mode: str = "last",
                alpha: float = 1.0, mpc_step: int | None = None) -> Tensor:
    """Goal cost of predicted latents (B, H+1, obs_dim) against z_goal (B or 1, obs_dim) -> (B,).

    `last`: cost of the final frame; `all`: 2^t-weighted mean over all H+1 frames;
    `staged`: `last` for mpc_step 0-4, then `all`.
    """
    mode = resolve_cost_mode(mode, mpc_step)
    if mode == "last":
        return frame_cost(z_pred[:, -1:], z_goal, visual_dim, alpha)[:, 0]
    per_frame = frame_cost(z_pred, z_goal, visual_dim, alpha)
    return per_frame @ frame_weights(z_pred.shape[1], z_pred.device, z_pred.dtype)


@dataclass
class LatentCost:
    """Callable latent goal cost with fixed settings; `at_step` resolves `staged` for one MPC step."""

    visual_dim: int
    """Number of leading visual latent dims (the rest is the proprio embedding)."""
    mode: str = "last"
    """`last`, `all` or `staged` (staged must be resolved with `at_step` before calling)."""
    alpha: float = 1.0
    """Weight of the proprio MSE term."""

    def __post_init__(self) -> None:
        resolve_cost_mode(self.mode, 0)  # validate early

    def at_step(self, mpc_step: int) -> "LatentCost":
        """Copy with `staged` resolved to `last` / `all` for this MPC iteration."""
        return replace(self, mode=resolve_cost_mode(self.mode, mpc_step))

    def __call__(self, z_pred: Tensor, z_goal: Tensor) -> Tensor:
        return latent_cost(z_pred, z_goal, self.visual_dim, self.mode, self.alpha)


# ----------------------------------------------------------------------------------------------
# Shared helpers
# ----------------------------------------------------------------------------------------------
class LatentModel(Protocol):
    """What the planners need from a world model."""

    obs_dim: int
    visual_dim: int

    def rollout(self, z_hist: Tensor, a_hist: Tensor, actions: Tensor) -> Tensor: ...


@dataclass
class PlanResult:
    """Output of one planning call for E episodes."""

    actions: Tensor
    """(E, H, A) planned normalised actions (CEM: the final mean; GD: the final iterate)."""
    cost: Tensor
    """(E,) cost of `actions` under the cost function."""
    history: Tensor
    """(E, iterations) CEM best sample cost per iteration, or (E, steps) GD cost before each step."""


def warm_start(prev_actions: Tensor, executed: int = 1) -> Tensor:
    """Drop the first `executed` steps of a (E, H, A) plan and append zero (normalised) actions."""
    horizon = prev_actions.shape[1]
    if not 0 <= executed <= horizon:
        raise ValueError(f"executed must be in [0, {horizon}], got {executed}")
    tail = prev_actions.new_zeros(prev_actions.shape[0], executed, prev_actions.shape[2])
    return torch.cat([prev_actions[:, executed:], tail], dim=1).detach()


def _batch(x: Tensor, n: int) -> Tensor:
    """Broadcast a batch-1 tensor to n rows (other sizes must already be n)."""
    if x.shape[0] == n:
        return x
    if x.shape[0] == 1:
        return x.expand(n, *x.shape[1:])
    raise ValueError(f"batch size {x.shape[0]} does not match {n} episodes")


def _prepare(horizon: int, z_hist: Tensor, a_hist: Tensor | None, z_goal: Tensor,
             init_mean: Tensor | None, generators: Sequence[torch.Generator] | None,
             model: Any) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Validate shapes, broadcast batch-1 inputs to E episodes, build the initial plan."""
    if a_hist is None:  # allowed for a 1-frame history
        act = init_mean.shape[-1] if init_mean is not None else model.action_dim
        a_hist = z_hist.new_zeros(z_hist.shape[0], z_hist.shape[1] - 1, act)
    sizes = [z_hist.shape[0], a_hist.shape[0], z_goal.shape[0]]
    if init_mean is not None:
        sizes.append(init_mean.shape[0])
    if generators is not None:
        sizes.append(len(generators))
    n_ep = max(sizes)
    if init_mean is None:
        init = z_hist.new_zeros(n_ep, horizon, a_hist.shape[-1])
    else:
        if init_mean.shape[1] != horizon:
            raise ValueError(f"init_mean horizon {init_mean.shape[1]} != planner horizon {horizon}")
        init = _batch(init_mean.detach().to(z_hist), n_ep).clone()
    if generators is not None and len(generators) != n_ep:
        raise ValueError(f"need one generator per episode: got {len(generators)} for {n_ep}")
    return _batch(z_hist, n_ep), _batch(a_hist, n_ep), _batch(z_goal, n_ep), init


def rollout_fn(model: Any, z_hist: Tensor, a_hist: Tensor | None) -> Callable[[Tensor], Tensor]:
    """``actions -> model.rollout(z_hist, a_hist, actions)``: the model's ``rollout_from`` where it has one
    (it does the work that does not depend on the actions once per planning call)."""
    prepare = getattr(model, "rollout_from", None)
    if prepare is not None:
        return prepare(z_hist, a_hist)
    return lambda actions: model.rollout(z_hist, a_hist, actions)


def _clamp(actions: Tensor, bound: float | None) -> Tensor:
    return actions if bound is None else actions.clamp(-bound, bound)


@contextmanager
def frozen_parameters(model: Any) -> Iterator[None]:
    """Temporarily set requires_grad=False on the model's trainable parameters; restore after."""
    params = getattr(model, "parameters", None)
    frozen = [p for p in params() if p.requires_grad] if callable(params) else []
    for p in frozen:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in frozen:
            p.requires_grad_(True)


# ----------------------------------------------------------------------------------------------
# CEM
# ----------------------------------------------------------------------------------------------
@dataclass
class CEMConfig:
    """Cross-entropy method settings (official: 200 samples, top 30, 10 iterations, std 1)."""

    horizon: int = 5
    """Planned model steps."""
    samples: int = 200
    """Candidate sequences per episode and iteration (sample 0 is the current mean)."""
    topk: int = 30
    """Elite count used to refit mean and std."""
    iterations: int = 10
    """CEM iterations per planning call."""
    init_std: float = 1.0
    """Initial sampling std in normalised action units, over the whole horizon."""
    min_std: float = 0.0
    """Lower bound on the refitted std (0: none)."""
    action_clamp: float | None = None
    """Clamp candidates to [-c, c] in normalised space (None: no clamp)."""


CEM_RANGES: dict[str, tuple[float, float, bool]] = {
    "horizon": (1, 50, False), "samples": (1, 10_000, False), "topk": (1, 10_000, False),
    "iterations": (1, 1000, False), "init_std": (0.0, 10.0, True), "min_std": (0.0, 10.0, False),
    "action_clamp": (0.0, 10.0, True)}
"""(low, high, low end excluded) of each CEM setting, checked by ``mpc.MPCConfig.validate`` so a planning
call's work stays bounded; ``topk`` is also at most ``samples``, ``action_clamp`` may be None"""


class CEMPlanner:
    """Batched CEM: each episode draws its noise from its own generator, so batching is exact."""

    def __init__(self, cfg: CEMConfig | None = None) -> None:
        self.cfg = cfg or CEMConfig()
        if not 1 <= self.cfg.topk <= self.cfg.samples:
            raise ValueError(f"need 1 <= topk <= samples, got {self.cfg.topk}, {self.cfg.samples}")

    def _noise(self, n_ep: int, like: Tensor, generators: Sequence[torch.Generator] | None) -> Tensor:
        """(E, N, H, A) standard normal noise, one generator per episode; sample 0 is zero."""
        shape = (self.cfg.samples, *like.shape[1:])
        if generators is None:
            noise = torch.randn((n_ep, *shape), device=like.device, dtype=like.dtype)
        else:
            noise = torch.stack([torch.randn(shape, generator=g, device=g.device, dtype=like.dtype)
                                 for g in generators]).to(like.device)
        noise[:, 0] = 0.0
        return noise

    def plan(self, model: LatentModel, z_hist: Tensor, a_hist: Tensor | None, z_goal: Tensor,
             init_mean: Tensor | None = None, generators: Sequence[torch.Generator] | None = None,
             cost_fn: CostFn | None = None) -> PlanResult:
        """Plan E episodes: z_hist (E, h, D), a_hist (E, h-1, A), z_goal (E, D), init_mean (E, H, A).

        `generators`: one per episode (None: torch's global RNG). `cost_fn` defaults to the `last`
        latent cost with alpha 1. Runs in inference mode (about 10% faster than no_grad on the small
        tensors of a replan); the returned tensors are ordinary ones.
        """
        with torch.inference_mode():
            plan = self._plan(model, z_hist, a_hist, z_goal, init_mean, generators, cost_fn)
        return PlanResult(*(t.clone() for t in (plan.actions, plan.cost, plan.history)))

    def _plan(self, model: LatentModel, z_hist: Tensor, a_hist: Tensor | None, z_goal: Tensor,
              init_mean: Tensor | None, generators: Sequence[torch.Generator] | None,
              cost_fn: CostFn | None) -> PlanResult:
        cfg = self.cfg
        cost_fn = cost_fn or LatentCost(model.visual_dim)
        z_hist, a_hist, z_goal, mean = _prepare(cfg.horizon, z_hist, a_hist, z_goal, init_mean,
                                                generators, model)
        n_ep, n = mean.shape[0], cfg.samples
        std = torch.full_like(mean, cfg.init_std)
        zg = z_goal.repeat_interleave(n, dim=0)  # the history stays one row per episode: rollout shares it
        roll = rollout_fn(model, z_hist, a_hist)
        history = mean.new_empty(n_ep, cfg.iterations)
        for it in range(cfg.iterations):
            noise = self._noise(n_ep, mean, generators)
            cand = _clamp(mean.unsqueeze(1) + std.unsqueeze(1) * noise, cfg.action_clamp)
            cost = cost_fn(roll(cand.flatten(0, 1)), zg).view(n_ep, n)
            idx = cost.topk(cfg.topk, dim=1, largest=False).indices
            elite = cand.gather(1, idx[:, :, None, None].expand(-1, -1, *cand.shape[2:]))
            mean = elite.mean(dim=1)
            std = (elite.std(dim=1) if cfg.topk > 1 else torch.zeros_like(mean)).clamp_min(cfg.min_std)
            history[:, it] = cost.min(dim=1).values
        final = cost_fn(roll(mean), z_goal)
        return PlanResult(actions=mean, cost=final, history=history)


# ----------------------------------------------------------------------------------------------
# Gradient descent
# ----------------------------------------------------------------------------------------------
@dataclass
class GDConfig:
    """Gradient-descent planner settings (official: Adam lr 0.1, 100 steps, cosine to 0)."""

    horizon: int = 5
    """Planned model steps."""
    steps: int = 100
    """Adam steps per planning call."""
    lr: float = 0.1
    """Initial Adam learning rate; decays to 0 over the steps with a cosine schedule."""
    action_clamp: float | None = None
    """Clamp actions to [-c, c] after every step (None: no clamp)."""


GD_RANGES: dict[str, tuple[float, float, bool]] = {
    "horizon": (1, 50, False), "steps": (1, 10_000, False), "lr": (0.0, 10.0, True), "action_clamp": (0.0, 10.0, True)}
"""(low, high, low end excluded) of each GD setting, checked by ``mpc.MPCConfig.validate``; ``action_clamp``
may be None"""


def cosine_lr(base_lr: float, step: int, total: int) -> float:
    """Cosine schedule from base_lr at step 0 towards 0 at step `total`."""
    return 0.5 * base_lr * (1.0 + math.cos(math.pi * step / total))


class GDPlanner:
    """Batched gradient descent on the actions through the model rollout (Adam, cosine lr)."""

    def __init__(self, cfg: GDConfig | None = None) -> None:
        self.cfg = cfg or GDConfig()

    def plan(self, model: LatentModel, z_hist: Tensor, a_hist: Tensor | None, z_goal: Tensor,
             init_mean: Tensor | None = None, generators: Sequence[torch.Generator] | None = None,
             cost_fn: CostFn | None = None) -> PlanResult:
        """Same signature as `CEMPlanner.plan`; zero-action init unless `init_mean` is given.

        `generators` is accepted for interface parity and unused (GD is deterministic). Costs are
        summed over episodes, so each episode's gradient is its own.
        """
        cfg = self.cfg
        cost_fn = cost_fn or LatentCost(model.visual_dim)
        z_hist, a_hist, z_goal, init = _prepare(cfg.horizon, z_hist, a_hist, z_goal, init_mean,
                                                generators, model)
        z_hist, a_hist, z_goal = z_hist.detach(), a_hist.detach(), z_goal.detach()
        actions = init.requires_grad_(True)
        opt = torch.optim.Adam([actions], lr=cfg.lr)
        history = init.new_empty(init.shape[0], cfg.steps)
        with frozen_parameters(model), torch.enable_grad():
            roll = rollout_fn(model, z_hist, a_hist)
            for k in range(cfg.steps):
                cost = cost_fn(roll(actions), z_goal)
                history[:, k] = cost.detach()
                (grad,) = torch.autograd.grad(cost.sum(), actions)
                for group in opt.param_groups:
                    group["lr"] = cosine_lr(cfg.lr, k, cfg.steps)
                actions.grad = grad
                opt.step()
                if cfg.action_clamp is not None:
                    with torch.no_grad():
                        actions.clamp_(-cfg.action_clamp, cfg.action_clamp)
            actions = actions.detach()
            with torch.no_grad():
                final = cost_fn(roll(actions), z_goal)
        return PlanResult(actions=actions, cost=final, history=history)


# ----------------------------------------------------------------------------------------------
# Factory
# ----------------------------------------------------------------------------------------------
Planner = CEMPlanner | GDPlanner
PLANNERS: dict[str, tuple[type, type]] = {"cem": (CEMPlanner, CEMConfig), "gd": (GDPlanner, GDConfig)}


def make_planner(name: str, **overrides: Any) -> Planner:
    """Build a planner by name (`cem` or `gd`) with config field overrides, e.g. samples=100."""
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; valid choices: {', '.join(PLANNERS)}")
    planner_cls, cfg_cls = PLANNERS[name]
    valid = {f.name for f in fields(cfg_cls)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"unknown {name} config fields {unknown}; valid: {', '.join(sorted(valid))}")
    return planner_cls(cfg_cls(**overrides))
