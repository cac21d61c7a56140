"""Median ms per replan for CEM (200 x 10) and GD (100 steps), batch 1 and batched over 50 episodes, and
the median adaptation ms per MPC step of every preset with its ratio to the CEM replan.

Usage: python benchmarks/planning_speed.py [--checkpoint CKPT] [--repeats 5] [--episodes 50]
Targets (2-core CPU): CEM <= 150 ms per replan; GD batched <= 40 ms per episode; one predlast+enclast
adaptation step <= 5% of a CEM replan (both per episode in a batch of --episodes).
Uses the default model config (weights do not change the cost; a checkpoint may be given).
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from adajepa_mini.adaptation import PRESETS, AdaptConfig, Adapter
from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.model import ModelConfig, WorldModel
from adajepa_mini.planning import CEMPlanner, GDPlanner, LatentCost
from adajepa_mini.settings import set_threads
from common import median_time, report


def problem(model: WorldModel, episodes: int):
    g = torch.Generator().manual_seed(0)
    z_hist = torch.randn(episodes, 3, model.obs_dim, generator=g)
    a_hist = torch.randn(episodes, 2, model.action_dim, generator=g)
    z_goal = torch.randn(episodes, model.obs_dim, generator=g)
    return z_hist, a_hist, z_goal, torch.zeros(episodes, 5, model.action_dim)


def adaptation_ms(model: WorldModel, preset: str, episodes: int, repeats: int, plan_ms: float) -> dict:
    """Median ms per episode of one MPC step's adaptation (buffer recent5 already full), batched over episodes."""
    rng = np.random.default_rng(0)
    size = model.cfg.image_size

    def transitions() -> list[dict]:
        return [{"pixels": tuple(rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8)),
                 "proprio": tuple(rng.normal(size=(2, 4)).astype(np.float32)),
                 "action": torch.from_numpy(rng.normal(size=model.action_dim).astype(np.float32))} for _ in range(episodes)]

    adapter = Adapter(model, episodes, AdaptConfig(preset=preset))
    ids = list(range(episodes))
    for _ in range(5):  # fill the buffers, as after five MPC steps
        adapter.observe(ids, transitions())
    data = [transitions() for _ in range(repeats + 1)]
    it = iter(data)
    ms = 1000 * median_time(lambda: adapter.observe(ids, next(it)), repeats) / episodes
    return {"adapt_ms_per_episode": round(ms, 2), "ratio_to_cem_replan": round(ms / plan_ms, 4)}


def main() -> None:
    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI sets it
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--episodes", type=int, default=50)
    args = p.parse_args()
    model = load_checkpoint(args.checkpoint)[0] if args.checkpoint else WorldModel(ModelConfig()).eval()
    cost = LatentCost(model.visual_dim, mode="all", alpha=1.0)
    res = {}
    for name, planner in (("cem", CEMPlanner()), ("gd", GDPlanner())):
        for e in (1, args.episodes):
            if name == "cem" and e > 1:
                reps = max(1, args.repeats // 2)
            else:
                reps = args.repeats
            zh, ah, zg, init = problem(model, e)
            gens = [torch.Generator().manual_seed(i) for i in range(e)]
            t = median_time(lambda: planner.plan(model, zh, ah, zg, init, generators=gens, cost_fn=cost), reps)
            res[f"{name}_batch{e}_ms_per_replan"] = round(1000 * t, 1)
            res[f"{name}_batch{e}_ms_per_episode"] = round(1000 * t / e, 1)
    plan_ms = res[f"cem_batch{args.episodes}_ms_per_episode"]
    res["adaptation"] = {p: adaptation_ms(model, p, args.episodes, args.repeats, plan_ms)
                         for p in PRESETS if p not in ("frozen", "custom")}
    res["targets"] = {"cem_batch1_ms_per_replan": 150, f"gd_batch{args.episodes}_ms_per_episode": 40,
                      "predlast+enclast adapt / cem replan": 0.05}
    res["meets_targets"] = (res["cem_batch1_ms_per_replan"] <= 150
                            and res[f"gd_batch{args.episodes}_ms_per_episode"] <= 40
                            and res["adaptation"]["predlast+enclast"]["ratio_to_cem_replan"] <= 0.05)
    report("planning_speed", {"model_config": model.cfg.to_dict(), **res})


if __name__ == "__main__":
    main()
