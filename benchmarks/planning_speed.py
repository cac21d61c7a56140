"""Median ms per replan for CEM (200 x 10) and GD (100 steps), at batch 1 and batched over 50 episodes, for the
absolute-position predictor and the rope predictor (cached rollout), on 1 and 2 torch threads; where the time
goes (a profile of one CEM replan by op kind); the FLOP-limit ratio (matmul GFLOP/s achieved over a measured
matmul peak); the median adaptation ms per MPC step of every preset with its ratio to the CEM replan (at batch 1,
and per episode batched); and, for the paper's preset, planning with the adapted weights next to the base model's.

Usage: python benchmarks/planning_speed.py [--repeats 5] [--episodes 50] [--threads 1,2] [--device cuda]
Targets (issue 19, 2-core CPU): CEM 200 x 10 <= 100 ms per replan at batch 1 and per episode batched over 50;
GD 100 steps batched over 50 <= 25 ms per episode; one predlast+enclast adaptation step <= 5% of a CEM replan.
Weights do not change the cost, so the models are freshly initialised default-size ones.
"""
from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from adajepa_mini.adaptation import PRESETS, AdaptConfig, Adapter
from adajepa_mini.model import MODEL_PRESETS, WorldModel
from adajepa_mini.planning import CEMPlanner, GDPlanner, LatentCost
from adajepa_mini.settings import keep_freed_memory, resolve_device
from common import median_time, report

MODELS = ("default", "rope")
OP_KINDS = {"matmul": ("addmm", "mm", "bmm", "linear", "matmul"),
            "attention": ("scaled_dot_product", "softmax"),
            "normalisation": ("layer_norm",),
            "activation": ("gelu",),
            "copies and concatenation": ("cat", "copy_", "stack", "clone", "repeat_interleave", "index_select")}

ADAPT_OP_KINDS = {"batched products (forwards, weight gradients)": ("bmm", "addmm", "mm", "linear"),
                  "optimiser step (abs, add, addcdiv)": ("addcdiv", "abs", "add_"),
                  "distance from the pretrained weights (sub, norm)": ("sub", "vector_norm"),
                  "finiteness check (sum)": ("sum",),
                  "encoder trunk (convolution, batch norm)": ("convolution", "batch_norm")}
"""op kinds of an adaptation step's profile (``breakdown_ms_all_episodes``)"""


def problem(model: WorldModel, episodes: int):
    g = torch.Generator().manual_seed(0)
    z_hist = torch.randn(episodes, 3, model.obs_dim, generator=g)
    a_hist = torch.randn(episodes, 2, model.action_dim, generator=g)
    z_goal = torch.randn(episodes, model.obs_dim, generator=g)
    dev = next(model.parameters()).device
    return (t.to(dev) for t in (z_hist, a_hist, z_goal, torch.zeros(episodes, 5, model.action_dim)))


def plan_fn(model: WorldModel, planner, episodes: int):
    """One planning call of ``episodes`` episodes (on a GPU: waited for, so that timing it times the work)."""
    zh, ah, zg, init = problem(model, episodes)
    dev = zh.device
    gens = [torch.Generator(device=dev).manual_seed(i) for i in range(episodes)]
    cost = LatentCost(model.visual_dim, mode="all", alpha=1.0)

    def fn():
        out = planner.plan(model, zh, ah, zg, init, generators=gens, cost_fn=cost)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        return out
    return fn


def op_kind(name: str, kinds: dict[str, tuple[str, ...]] = OP_KINDS) -> str:
    for kind, keys in kinds.items():
        if any(k in name for k in keys):
            return kind
    return "other tensor ops"


def breakdown(fn, wall_ms: float, kinds: dict[str, tuple[str, ...]] = OP_KINDS) -> dict[str, float]:
    """ms per call by op kind (profiler self time), and the rest of the wall time: Python and dispatch."""
    fn()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    ms: dict[str, float] = defaultdict(float)
    for e in prof.key_averages():
        ms[op_kind(e.key, kinds)] += e.self_cpu_time_total / 1000
    total = sum(ms.values())
    # the profiler's own overhead inflates its total: scale the kinds to the un-profiled wall time
    out = {k: round(v * wall_ms / total, 1) for k, v in sorted(ms.items(), key=lambda kv: -kv[1])}
    out["profiled_total_ms"] = round(total, 1)
    return out


def matmul_gflop(fn) -> float:
    """GFLOP of one call (matrix products only: FlopCounterMode counts those)."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def matmul_peak(repeats: int, device: torch.device) -> float:
    """GFLOP/s of the predictor's largest product at CEM's batch (200 x 128 @ 128 x 384, with bias) and of a
    large square one; the larger is the peak the FLOP-limit ratio divides by."""
    best = 0.0
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for m, k, n in ((200, 128, 384), (2000, 128, 384), (1024, 1024, 1024)):
        x, w, b = (torch.randn(*s, device=device) for s in ((m, k), (n, k), (n,)))
        t = median_time(lambda: ([torch.nn.functional.linear(x, w, b) for _ in range(20)], sync()), repeats) / 20
        best = max(best, 2 * m * k * n / t / 1e9)
    return best


def adaptation_ms(model: WorldModel, preset: str, episodes: int, repeats: int, plan_ms: float,
                  batched_plan_ms: float, planning: bool = False) -> dict:
    """Median ms per episode of one MPC step's adaptation (buffer recent5 already full), batched over episodes,
    over a CEM replan at batch 1 (``plan_ms``) and per episode batched (``batched_plan_ms``); with ``planning``
    also CEM and GD planning with the adapted weights next to the base model's."""
    rng = np.random.default_rng(0)
    size = model.cfg.image_size

    def transitions() -> list[dict]:
        return [{"pixels": tuple(rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8)),
                 "proprio": tuple(rng.normal(size=(2, 4)).astype(np.float32)),
                 "action": torch.from_numpy(rng.normal(size=model.action_dim).astype(np.float32))}
                for _ in range(episodes)]

    adapter = Adapter(model, episodes, AdaptConfig(preset=preset))
    ids = list(range(episodes))
    for _ in range(5):  # fill the buffers, as after five MPC steps
        adapter.observe(ids, transitions())
    data = [transitions() for _ in range(repeats + 1)]
    it = iter(data)
    ms = 1000 * median_time(lambda: adapter.observe(ids, next(it)), repeats) / episodes
    out = {"adapt_ms_per_episode": round(ms, 2), "ratio_to_cem_replan": round(ms / plan_ms, 4),
           "ratio_to_cem_batched_replan": round(ms / batched_plan_ms, 4)}
    if planning:  # where one step of all episodes goes; planning with the adapted weights vs the base model
        extra = iter([transitions() for _ in range(2)])
        if next(model.parameters()).device.type == "cpu":  # (a CPU profile)
            out["breakdown_ms_all_episodes"] = breakdown(lambda: adapter.observe(ids, next(extra)), ms * episodes,
                                                         ADAPT_OP_KINDS)
        for name, planner in (("cem", CEMPlanner()), ("gd", GDPlanner())):
            frozen, adapted = (1000 * median_time(plan_fn(m, planner, episodes), repeats) / episodes
                               for m in (model, adapter.model_for(ids)))
            out[f"{name}_batch{episodes}_frozen_ms_per_episode"] = round(frozen, 1)
            out[f"{name}_batch{episodes}_adapted_ms_per_episode"] = round(adapted, 1)
            out[f"{name}_adapted_over_frozen"] = round(adapted / frozen, 2)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--threads", default="1,2", help="torch thread counts to time, comma-separated")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (a GPU run writes planning_speed_cuda.json)")
    args = p.parse_args()
    device = resolve_device(args.device)
    E = args.episodes
    res: dict = {"device": str(device), "models": {}, "keeps_freed_memory": keep_freed_memory()}
    if device.type == "cuda":
        res["gpu"] = torch.cuda.get_device_name(device)
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        peak = matmul_peak(args.repeats, device)
        res.setdefault("matmul_peak_gflop_s", {})[f"threads{threads}"] = round(peak, 1)
        for name in MODELS:
            torch.manual_seed(0)
            model = WorldModel(MODEL_PRESETS[name]).eval().to(device)
            row = res["models"].setdefault(name, {"positions": model.cfg.positions})
            timing = row.setdefault(f"threads{threads}", {})
            for planner_name, planner in (("cem", CEMPlanner()), ("gd", GDPlanner())):
                for e in (1, E):
                    fn = plan_fn(model, planner, e)
                    reps = max(1, args.repeats // 2) if planner_name == "cem" and e > 1 else args.repeats
                    ms = 1000 * median_time(fn, reps)
                    timing[f"{planner_name}_batch{e}_ms_per_episode"] = round(ms / e, 1)
                    if planner_name == "cem" and e == 1:
                        gflop = matmul_gflop(fn)
                        timing["cem_batch1_matmul_gflop"] = round(gflop, 2)
                        timing["cem_batch1_gflop_s"] = round(gflop / ms * 1000, 1)
                        timing["cem_batch1_flop_limit_ratio"] = round(gflop / ms * 1000 / peak, 3)
                        if threads == 1 and device.type == "cpu":
                            timing["cem_batch1_breakdown_ms"] = breakdown(fn, ms)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = WorldModel(MODEL_PRESETS["rope"]).eval().to(device)
    plan_ms = res["models"]["rope"]["threads1"]["cem_batch1_ms_per_episode"]
    batched_ms = res["models"]["rope"]["threads1"][f"cem_batch{E}_ms_per_episode"]
    res["adaptation_rope_threads1"] = {p: adaptation_ms(model, p, E, args.repeats, plan_ms, batched_ms,
                                                        planning=p == "predlast+enclast")
                                       for p in PRESETS if p not in ("frozen", "custom")}
    rope = res["models"]["rope"]
    best = {k: min(t[k] for t in rope.values() if isinstance(t, dict))
            for k in ("cem_batch1_ms_per_episode", f"cem_batch{E}_ms_per_episode", f"gd_batch{E}_ms_per_episode")}
    res["targets"] = {"cem_batch1_ms_per_episode": 100, f"cem_batch{E}_ms_per_episode": 100,
                      f"gd_batch{E}_ms_per_episode": 25, "predlast+enclast adapt / cem replan": 0.05}
    res["rope_best_over_threads"] = best
    res["meets_targets"] = {k: (best[k] if k in best else
                                res["adaptation_rope_threads1"]["predlast+enclast"]["ratio_to_cem_replan"]) <= v
                            for k, v in res["targets"].items()}
    report("planning_speed" + ("" if device.type == "cpu" else "_cuda"), res)


if __name__ == "__main__":
    main()
