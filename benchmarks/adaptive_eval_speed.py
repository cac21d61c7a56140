"""Wall time of a 50-episode adaptive evaluation vs the frozen one on the same episodes (CEM, batched).

Usage: python benchmarks/adaptive_eval_speed.py [--checkpoint CKPT] [--planner cem|gd] [--episodes 50] [--max-steps 8]
[--shift dark] [--preset norm-only] [--norm-mode eval|train]
Target: adaptive (predlast+enclast) wall time <= 1.3x frozen. Episodes stop on success, so the ratio per
executed MPC step (wall time / steps run) is reported beside the raw ratio. Tuning seed 100, not 0-2.
The default loop has no gate (every step updates).
Writes benchmarks/results/adaptive_eval_speed[_gd][_SHIFT][_PRESET][_NORM].json (preset and norm mode named when
not the defaults).
"""
from __future__ import annotations

import argparse

from adajepa_mini.adaptation import AdaptConfig, make_adapter_factory
from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.evaluation import EvalConfig, evaluate
from adajepa_mini.mpc import MPCConfig
from adajepa_mini.settings import set_threads
from adajepa_mini.shipped import ShippedBundle, default_goal_source
from common import report


def main() -> None:
    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI sets it
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=str(ShippedBundle("pusht").checkpoint))
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--max-steps", type=int, default=8)
    p.add_argument("--planner", default="cem", help="cem or gd")
    p.add_argument("--preset", default="predlast+enclast")
    p.add_argument("--shift", default=None, help="visual shift of the evaluation (default: none)")
    p.add_argument("--norm-mode", default=AdaptConfig.norm_mode, help="auto, eval or train (AdaptConfig.norm_mode)")
    args = p.parse_args()
    model, payload = load_checkpoint(args.checkpoint)
    cfg = EvalConfig(checkpoint=args.checkpoint, data=default_goal_source(args.checkpoint, payload),
                     episodes=args.episodes, seeds=(100,), shift=args.shift, mpc=MPCConfig(planner=args.planner, max_steps=args.max_steps),
                     batch=args.episodes)
    runs = {"frozen": evaluate(cfg, model=model, progress=True),
            args.preset: evaluate(cfg, model=model, progress=True, label=args.preset,
                                  adapter_factory=make_adapter_factory(AdaptConfig(preset=args.preset,
                                                                                  norm_mode=args.norm_mode)))}
    out = {}
    for name, r in runs.items():
        steps = sum(e["mpc_steps"] for e in r["episodes"])
        out[name] = {"wall_s": r["wall_s"], "mpc_steps_run": steps, "ms_per_mpc_step": round(1000 * r["wall_s"] / steps, 1),
                     "success_rate": r["success_rate"], "plan_ms_median": r["plan_ms_median"],
                     "adapt_ms_median": r.get("adapt_ms_median")}
    f, a = out["frozen"], out[args.preset]
    name = ("adaptive_eval_speed" + ("_gd" if args.planner == "gd" else "") + (f"_{args.shift}" if args.shift else "")
            + (f"_{args.preset}" if args.preset != AdaptConfig.preset else "")
            + (f"_{args.norm_mode}" if args.norm_mode != AdaptConfig.norm_mode else ""))
    report(name, {"checkpoint": args.checkpoint, "planner": args.planner, "shift": args.shift, "episodes": args.episodes,
                  "preset": args.preset, "norm_mode": args.norm_mode,
                  "max_steps": args.max_steps, "runs": out,
                  "wall_ratio": round(a["wall_s"] / f["wall_s"], 3),
                  "per_step_ratio": round(a["ms_per_mpc_step"] / f["ms_per_mpc_step"], 3),
                  "update_fraction": runs[args.preset].get("adapt_update_fraction"), "target_ratio": 1.3})


if __name__ == "__main__":
    main()
