"""Planner and cost tests on a linear latent model with a closed-form optimum."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from adajepa_mini.planning import (
    CEMConfig, CEMPlanner, GDConfig, GDPlanner, LatentCost, frame_weights, latent_cost,
    make_planner, resolve_cost_mode, warm_start,
)

OBS, VIS, ACT, H = 3, 2, 2, 5
DT = torch.float64


class LinearLatentModel(nn.Module):
    """z_{t+1} = z_t + a_t @ B; history before the current latent is ignored."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.obs_dim, self.visual_dim, self.action_dim = OBS, VIS, ACT
        self.B = nn.Parameter(torch.randn(ACT, OBS, generator=g, dtype=DT))
        self.calls = 0

    def rollout(self, z_hist: torch.Tensor, a_hist: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        z0 = z_hist[:, -1].repeat_interleave(actions.shape[0] // z_hist.shape[0], 0)  # episode-major rows
        return torch.cat([z0[:, None], z0[:, None] + (actions @ self.B).cumsum(1)], dim=1)


def problem(n_ep: int, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Histories (E, 2, OBS), executed actions (E, 1, ACT) and reachable goals (E, OBS)."""
    g = torch.Generator().manual_seed(seed)
    z_hist = torch.randn(n_ep, 2, OBS, generator=g, dtype=DT)
    a_hist = torch.randn(n_ep, 1, ACT, generator=g, dtype=DT)
    reach = torch.randn(n_ep, ACT, generator=g, dtype=DT) * 2 @ LinearLatentModel().B.detach()
    return z_hist, a_hist, z_hist[:, -1] + reach


def analytic_optimum(model: LinearLatentModel, z_hist, a_hist, z_goal, cost: LatentCost, horizon: int = H):
    """Exact minimiser of the (quadratic) cost for each episode via weighted least squares."""
    best_a, best_c = [], []
    for e in range(z_goal.shape[0]):
        zh, ah, zg = z_hist[e:e + 1], a_hist[e:e + 1], z_goal[e:e + 1]

        def flat(a: torch.Tensor) -> torch.Tensor:
            return model.rollout(zh, ah, a.view(1, horizon, ACT))[0, 1:].reshape(-1)

        zero = torch.zeros(horizon * ACT, dtype=DT)
        with torch.no_grad():
            c = flat(zero)
        jac = torch.autograd.functional.jacobian(flat, zero).detach()
        per_dim = torch.tensor([1 / VIS] * VIS + [cost.alpha / (OBS - VIS)] * (OBS - VIS), dtype=DT)
        if cost.mode == "all":
            w_t = frame_weights(horizon + 1, dtype=DT)[1:]
        else:
            w_t = torch.tensor([0.0] * (horizon - 1) + [1.0], dtype=DT)
        w = (w_t[:, None] * per_dim[None]).reshape(-1).sqrt()
        a = torch.linalg.lstsq(w[:, None] * jac, -(w * (c - zg[0].repeat(horizon))))[0].view(1, horizon, ACT)
        best_a.append(a)
        best_c.append(cost(model.rollout(zh, ah, a), zg).detach())
    return torch.cat(best_a), torch.cat(best_c)


def gens(seeds) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(s) for s in seeds]


# ------------------------------------------------------------------------------------ costs
def test_all_weights_and_last_ignores_earlier_frames():
    w = frame_weights(H + 1, dtype=DT)
    assert torch.allclose(w, 2.0 ** torch.arange(H + 1, dtype=DT) / 63)
    goal = torch.zeros(1, OBS, dtype=DT)
    per_frame = torch.arange(1.0, H + 2, dtype=DT)  # frame t has per-dim squared error (t+1)
    z = per_frame.sqrt()[None, :, None].expand(1, H + 1, OBS).clone()
    c_all = latent_cost(z, goal, VIS, "all", alpha=1.0)
    assert torch.allclose(c_all, (w * 2 * per_frame).sum()[None])
    c_last = latent_cost(z, goal, VIS, "last", alpha=1.0)
    assert torch.allclose(c_last, torch.tensor([2 * per_frame[-1]], dtype=DT))
    z2 = z.clone()
    z2[:, :-1] += 5.0
    assert torch.equal(latent_cost(z2, goal, VIS, "last", 1.0), c_last)
    assert not torch.allclose(latent_cost(z2, goal, VIS, "all", 1.0), c_all)


def test_alpha_weights_proprio():
    goal = torch.zeros(2, OBS, dtype=DT)
    z = torch.zeros(2, H + 1, OBS, dtype=DT)
    z[..., VIS:] = 2.0  # proprio error 4 per dim, visual exact
    for alpha in (0.0, 0.5, 1.0):
        assert torch.allclose(latent_cost(z, goal, VIS, "last", alpha), torch.full((2,), 4 * alpha, dtype=DT))
    z[..., :VIS] = 1.0
    assert torch.allclose(latent_cost(z, goal, VIS, "last", 0.0), torch.ones(2, dtype=DT))


def test_staged_and_mode_errors():
    assert [resolve_cost_mode("staged", s) for s in range(7)] == ["last"] * 5 + ["all"] * 2
    assert resolve_cost_mode("all", 0) == "all" and resolve_cost_mode("last", 9) == "last"
    z, goal = torch.randn(2, H + 1, OBS), torch.randn(1, OBS)
    assert torch.equal(latent_cost(z, goal, VIS, "staged", 1.0, mpc_step=4), latent_cost(z, goal, VIS, "last"))
    assert torch.equal(latent_cost(z, goal, VIS, "staged", 1.0, mpc_step=5), latent_cost(z, goal, VIS, "all"))
    assert LatentCost(VIS, "staged").at_step(5).mode == "all"
    with pytest.raises(ValueError, match="last, all, staged"):
        latent_cost(z, goal, VIS, "final")
    with pytest.raises(ValueError, match="mpc_step"):
        latent_cost(z, goal, VIS, "staged")


def test_warm_start():
    prev = torch.arange(2 * H * ACT, dtype=DT).view(2, H, ACT)
    ws = warm_start(prev)
    assert torch.equal(ws[:, :-1], prev[:, 1:]) and torch.equal(ws[:, -1], torch.zeros(2, ACT, dtype=DT))
    ws2 = warm_start(prev, executed=2)
    assert torch.equal(ws2[:, :-2], prev[:, 2:]) and not ws2[:, -2:].any()
    with pytest.raises(ValueError):
        warm_start(prev, executed=H + 1)


# ---------------------------------------------------------------------------------- planners
def zero_plan_cost(model, zh, ah, zg, cost, horizon: int = H) -> torch.Tensor:
    return cost(model.rollout(zh, ah, torch.zeros(zg.shape[0], horizon, ACT, dtype=DT)), zg).detach()


@pytest.mark.parametrize("mode", ["all", "last"])
def test_cem_reaches_analytic_optimum(mode):
    model = LinearLatentModel()
    zh, ah, zg = problem(3)
    cost = LatentCost(VIS, mode, alpha=1.0)
    _, c_opt = analytic_optimum(model, zh, ah, zg, cost)
    c0 = zero_plan_cost(model, zh, ah, zg, cost)
    res = CEMPlanner().plan(model, zh, ah, zg, None, gens(range(3)), cost)  # official 200/30/10
    assert res.actions.shape == (3, H, ACT) and res.cost.shape == (3,) and res.history.shape == (3, 10)
    assert (res.cost - c_opt < 0.05 * (c0 - c_opt)).all(), (res.cost, c_opt, c0)
    assert torch.allclose(res.cost, cost(model.rollout(zh, ah, res.actions), zg))
    if mode == "all":  # far from the optimum at first: the best sample improves a lot
        assert (res.history[:, -1] - c_opt < 0.3 * (res.history[:, 0] - c_opt)).all()


def test_gd_reaches_analytic_optimum():
    model = LinearLatentModel()
    zh, ah, zg = problem(3)
    cost = LatentCost(VIS, "all", alpha=0.5)
    _, c_opt = analytic_optimum(model, zh, ah, zg, cost)
    c0 = zero_plan_cost(model, zh, ah, zg, cost)
    res = GDPlanner().plan(model, zh, ah, zg, cost_fn=cost)  # official Adam 0.1, 100 steps, cosine
    assert res.history.shape == (3, 100)
    assert torch.allclose(res.history[:, 0], c0)  # zero-action init
    assert (res.history[:, -1] < res.history[:, 0]).all()
    assert (res.cost - c_opt < 0.05 * (c0 - c_opt)).all(), (res.cost, c_opt, c0)


def test_gd_matches_unique_analytic_actions():
    model = LinearLatentModel()
    zh, ah, zg = problem(3)
    cost = LatentCost(VIS, "last", alpha=1.0)
    a_opt, c_opt = analytic_optimum(model, zh, ah, zg, cost, horizon=1)  # 2 unknowns, 3 equations
    res = GDPlanner(GDConfig(horizon=1, steps=1000)).plan(model, zh, ah, zg, cost_fn=cost)
    assert torch.allclose(res.actions, a_opt, atol=1e-6) and torch.allclose(res.cost, c_opt, atol=1e-10)


def test_cem_sample_zero_is_the_mean():
    model = LinearLatentModel()
    zh, ah, zg = problem(2)
    cost = LatentCost(VIS, "all")
    a_opt, c_opt = analytic_optimum(model, zh, ah, zg, cost)
    # the optimum as the mean: no random sample can beat it, so the best cost is exactly its cost
    res = CEMPlanner(CEMConfig(iterations=1)).plan(model, zh, ah, zg, a_opt, gens([0, 1]), cost)
    assert torch.allclose(res.history[:, 0], c_opt, atol=1e-12)
    init = torch.randn(2, H, ACT, dtype=DT, generator=torch.Generator().manual_seed(3))
    res0 = CEMPlanner(CEMConfig(init_std=0.0, iterations=2)).plan(model, zh, ah, zg, init, gens([0, 1]), cost)
    assert torch.allclose(res0.actions, init, atol=1e-12)


@pytest.mark.parametrize("name", ["cem", "gd"])
def test_batched_equals_one_episode_at_a_time(name):
    model = LinearLatentModel()
    n_ep = 4
    zh, ah, zg = problem(n_ep)
    init = warm_start(torch.randn(n_ep, H, ACT, dtype=DT, generator=torch.Generator().manual_seed(5)))
    planner = make_planner(name, iterations=3) if name == "cem" else make_planner(name, steps=20)
    cost = LatentCost(VIS, "all")
    batched = planner.plan(model, zh, ah, zg, init, gens(range(n_ep)), cost)
    for e in range(n_ep):
        alone = planner.plan(model, zh[e:e + 1], ah[e:e + 1], zg[e:e + 1], init[e:e + 1], gens([e]), cost)
        assert torch.allclose(batched.actions[e:e + 1], alone.actions, rtol=1e-9, atol=1e-10)
        assert torch.allclose(batched.history[e:e + 1], alone.history, rtol=1e-9, atol=1e-10)


def test_cem_seeds_and_one_rollout_per_iteration():
    model = LinearLatentModel()
    zh, ah, zg = problem(2)
    planner = CEMPlanner(CEMConfig(iterations=3))
    a = planner.plan(model, zh, ah, zg, None, gens([0, 1])).actions
    model.calls = 0
    b = planner.plan(model, zh, ah, zg, None, gens([0, 1])).actions
    assert model.calls == 3 + 1  # one batched rollout per iteration + the final mean's cost
    c = planner.plan(model, zh, ah, zg, None, gens([7, 8])).actions
    assert torch.equal(a, b) and not torch.allclose(a, c)


def test_broadcast_batch_one_history():
    model = LinearLatentModel()
    zh, ah, zg = problem(3)
    planner = CEMPlanner(CEMConfig(iterations=2, samples=20, topk=5))
    res = planner.plan(model, zh[:1], ah[:1], zg, None, gens(range(3)))
    full = planner.plan(model, zh[:1].expand(3, -1, -1), ah[:1].expand(3, -1, -1), zg, None, gens(range(3)))
    assert torch.allclose(res.actions, full.actions)


def test_planners_leave_model_parameters_alone():
    model = LinearLatentModel()
    model.frozen = nn.Parameter(torch.ones(1, dtype=DT), requires_grad=False)
    before = model.B.detach().clone()
    zh, ah, zg = problem(2)
    res = GDPlanner(GDConfig(steps=5)).plan(model, zh, ah, zg)
    CEMPlanner(CEMConfig(iterations=2)).plan(model, zh, ah, zg, None, gens([0, 1]))
    assert model.B.grad is None and model.frozen.grad is None
    assert torch.equal(model.B, before)
    assert model.B.requires_grad and not model.frozen.requires_grad
    assert not res.actions.requires_grad and not res.cost.requires_grad
    with torch.no_grad():  # GD still works when called under no_grad
        assert GDPlanner(GDConfig(steps=3)).plan(model, zh, ah, zg).history.shape == (2, 3)


def test_make_planner():
    assert isinstance(make_planner("cem"), CEMPlanner) and isinstance(make_planner("gd"), GDPlanner)
    cem = make_planner("cem", samples=50, topk=5)
    assert (cem.cfg.samples, cem.cfg.topk, cem.cfg.iterations, cem.cfg.init_std) == (50, 5, 10, 1.0)
    assert (GDConfig().horizon, GDConfig().steps, GDConfig().lr) == (5, 100, 0.1)
    with pytest.raises(ValueError, match="cem, gd"):
        make_planner("mppi")
    with pytest.raises(ValueError, match="samples"):
        make_planner("gd", samples=3)


@pytest.mark.parametrize("name", ["cem", "gd"])
def test_one_frame_history_without_actions(name):
    model = LinearLatentModel()
    zh, _, zg = problem(2)
    planner = make_planner(name, iterations=2) if name == "cem" else make_planner(name, steps=3)
    res = planner.plan(model, zh[:, -1:], None, zg, None, gens([0, 1]))
    assert res.actions.shape == (2, H, ACT) and torch.isfinite(res.cost).all()
