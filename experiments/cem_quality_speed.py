"""CEM quality/speed curve: samples x iterations against success and planning time on the same goals (issue 19).

Usage: python experiments/cem_quality_speed.py --checkpoint adajepa_mini/checkpoints/pointmaze_rope.pt
           [--env pointmaze --maze medium] [--samples 50,100,200] [--iterations 3,5,10] [--seeds 100,101]
           [--episodes 50] [--workers 1] [--out results/cem_quality_speed]
Every (samples, iterations) cell is one frozen ``evaluate`` (elites: 15% of the samples, as the paper's
30 of 200) through the sweep runner, so an interrupted run resumes. Tune on seeds >= 100: the default is
chosen from this curve, then reported on seeds 0-2. The cells' own plan times depend on what else ran
beside them, so the speed axis is timed afterwards: the median of 3 batched replans (``--episodes`` of
them, random latents, the checkpoint's model) on this process's one thread. Writes ``<out>/cells/``,
``<out>/curve.json``, ``<out>/curve.md`` and ``<out>/curve.png`` (success against ms per replan).
"""
from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

from adajepa_mini.checkpoint import load_checkpoint  # noqa: E402
from adajepa_mini.evaluation import wilson_interval  # noqa: E402
from adajepa_mini.planning import CEMConfig, CEMPlanner, LatentCost  # noqa: E402
from adajepa_mini.storage import atomic_write_bytes, atomic_write_json  # noqa: E402
from adajepa_mini.sweep import Cell, run_sweep  # noqa: E402

ELITE_FRACTION = 0.15


def ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",")]


def grid(args: argparse.Namespace) -> list[Cell]:
    where = {"maze": args.maze} if args.env == "pointmaze" else {"shape": args.shape}
    cells = []
    for n in args.samples:
        for it in args.iterations:
            cem = {"samples": n, "topk": max(1, round(ELITE_FRACTION * n)), "iterations": it}
            spec = {"eval": {"checkpoint": args.checkpoint, "env": args.env, **where, "episodes": args.episodes,
                             "batch": args.episodes, "seeds": args.seeds, "mpc": {"planner": "cem", "cem": cem}}}
            cells.append(Cell(f"cem{n}x{it}", "adajepa_mini.cells:evaluate_cell", spec))
    return cells


def replan_ms(checkpoint: str, cem: dict, episodes: int, repeats: int = 3) -> float:
    """Median ms per episode of one batched CEM replan with these sizes (random latents, one thread)."""
    torch.set_num_threads(1)
    model = load_checkpoint(checkpoint)[0]
    g = torch.Generator().manual_seed(0)
    zh = torch.randn(episodes, 3, model.obs_dim, generator=g)
    ah = torch.randn(episodes, 2, model.action_dim, generator=g)
    zg = torch.randn(episodes, model.obs_dim, generator=g)
    planner, cost = CEMPlanner(CEMConfig(**cem)), LatentCost(model.visual_dim, mode="all", alpha=0.0)
    gens = [torch.Generator().manual_seed(i) for i in range(episodes)]
    times = []
    for i in range(repeats + 1):
        t = time.perf_counter()
        planner.plan(model, zh, ah, zg, generators=gens, cost_fn=cost)
        if i:
            times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times) / episodes


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--env", default="pointmaze", choices=("pushobj", "pointmaze"))
    p.add_argument("--maze", default="medium")
    p.add_argument("--shape", default="T")
    p.add_argument("--samples", type=ints, default=[50, 100, 200])
    p.add_argument("--iterations", type=ints, default=[3, 5, 10])
    p.add_argument("--seeds", type=ints, default=[100, 101])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", default="results/cem_quality_speed")
    args = p.parse_args()
    if min(args.seeds) < 100:
        sys.exit("error: --seeds: tune on seeds >= 100 (0-2 are the reporting seeds)")
    out = Path(args.out)
    cells = grid(args)
    summary = run_sweep(cells, out, workers=args.workers)
    if summary["failed"]:
        sys.exit(f"error: cells failed: {summary['errors']}")
    rows = []
    for c in cells:
        r = json.loads((out / "cells" / f"{c.id}.json").read_text())
        res, cem = summary["results"][c.id], c.spec["eval"]["mpc"]["cem"]
        ms = sorted(s["plan_ms"] for e in res["episodes"] for s in e["steps"])
        k = sum(e["success"] for e in res["episodes"])
        lo, hi = wilson_interval(k, len(res["episodes"]))
        rows.append({"samples": cem["samples"], "iterations": cem["iterations"], "topk": cem["topk"],
                     "success": res["success_rate"], "ci95": [lo, hi], "episodes": len(res["episodes"]),
                     "replan_ms_per_episode": round(replan_ms(args.checkpoint, cem, args.episodes), 1),
                     "in_run_median_plan_ms": ms[len(ms) // 2], "wall_s": r["wall_s"]})
    rows.sort(key=lambda r: (r["samples"], r["iterations"]))
    command = "python " + " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]])
    atomic_write_json(out / "curve.json", {"command": command, "seeds": args.seeds, "rows": rows})
    lines = [f"CEM quality/speed on {args.env} {args.maze if args.env == 'pointmaze' else args.shape}, frozen "
             f"`{args.checkpoint}`, seeds {','.join(map(str, args.seeds))} x {args.episodes} episodes", "",
             "| samples x iterations | elites | success % (95% CI) | ms per replan (per episode, batched) |",
             "|---|---|---|---|"]
    lines += [f"| {r['samples']} x {r['iterations']} | {r['topk']} | {100 * r['success']:.1f} "
              f"({100 * r['ci95'][0]:.0f}-{100 * r['ci95'][1]:.0f}) | {r['replan_ms_per_episode']:.1f} |"
              for r in rows]
    lines += ["", f"Made by: `{command}`", ""]
    atomic_write_bytes(out / "curve.md", "\n".join(lines).encode())
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for n in sorted({r["samples"] for r in rows}):
        sel = [r for r in rows if r["samples"] == n]
        ax.plot([r["replan_ms_per_episode"] for r in sel], [100 * r["success"] for r in sel], "o-",
                label=f"{n} samples")
        for r in sel:
            ax.annotate(f"x{r['iterations']}", (r["replan_ms_per_episode"], 100 * r["success"]), fontsize=7)
    ax.set(xlabel="ms per replan (per episode, batched)", ylabel="success %", title="CEM quality / speed")
    ax.legend()
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=120)
    atomic_write_bytes(out / "curve.png", buf.getvalue())
    print("\n".join(lines))


if __name__ == "__main__":
    main()
