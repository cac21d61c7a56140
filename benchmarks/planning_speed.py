"""Median ms per replan for CEM (200 x 10) and GD (100 steps), batch 1 and batched over 50 episodes.

Usage: python benchmarks/planning_speed.py [--checkpoint CKPT] [--repeats 5] [--episodes 50]
Targets (2-core CPU): CEM <= 150 ms per replan; GD batched <= 40 ms per episode.
Uses the default model config (weights do not change the cost; a checkpoint may be given).
"""
from __future__ import annotations

import argparse

import torch

from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.model import ModelConfig, WorldModel
from adajepa_mini.planning import CEMPlanner, GDPlanner, LatentCost
from common import median_time, report


def problem(model: WorldModel, episodes: int):
    g = torch.Generator().manual_seed(0)
    z_hist = torch.randn(episodes, 3, model.obs_dim, generator=g)
    a_hist = torch.randn(episodes, 2, 10, generator=g)
    z_goal = torch.randn(episodes, model.obs_dim, generator=g)
    return z_hist, a_hist, z_goal, torch.zeros(episodes, 5, 10)


def main() -> None:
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
    res["targets"] = {"cem_batch1_ms_per_replan": 150, f"gd_batch{args.episodes}_ms_per_episode": 40}
    res["meets_targets"] = (res["cem_batch1_ms_per_replan"] <= 150
                            and res[f"gd_batch{args.episodes}_ms_per_episode"] <= 40)
    report("planning_speed", {"model_config": model.cfg.to_dict(), **res})


if __name__ == "__main__":
    main()
