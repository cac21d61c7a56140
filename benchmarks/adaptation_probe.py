"""Does one adaptation step lower the loss it descends? Buffer loss before/after per config, on recorded
test-trajectory actions replayed in a shifted env (no planning, so it runs in about a minute).

Usage: python benchmarks/adaptation_probe.py --checkpoint runs/quick/model.pt --data data/pusht --shift dark
Prints, per adaptation config, the mean buffer loss before and after each update and the loss on each
newly observed transition (before its update) over 8 MPC-sized chunks of 6 trajectories.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from adajepa_mini.adaptation import AdaptConfig, Adapter
from adajepa_mini.checkpoint import load_checkpoint, trained_physics
from adajepa_mini.data import FRAMESKIP, load_goal_split
from adajepa_mini.envs import PushObjEnv
from adajepa_mini.settings import set_threads
from common import report

CONFIGS = {
    "predlast+enclast (defaults)": {},
    "predlast+enclast lr x0.1": {"lr_scale": 0.1},
    "predlast+enclast lr x10": {"lr_scale": 10},
    "encoder.proj only": {"preset": "custom", "custom": ["encoder.proj.*"]},
    "predlast+encfrozen": {"preset": "predlast+encfrozen"},
    "predlast+encfrozen lr x3": {"preset": "predlast+encfrozen", "lr_scale": 3},
    "predlast+enclast enc lr 1e-6": {"enc_lr": 1e-6},
    "predlast+enclast no stop-grad": {"stop_grad": False},
}


def chunks(model, split, env: PushObjEnv, traj: int, n: int) -> list[dict]:
    """n consecutive FRAMESKIP-step chunks replaying a recorded trajectory's actions, as run_episodes passes them."""
    obs, _ = env.reset(seed=traj, options={"state": split.states[traj, 0]})
    out = []
    for k in range(n):
        acts = split.actions[traj, FRAMESKIP * k: FRAMESKIP * (k + 1)]
        for a in acts:
            nxt, *_ = env.step(a)
        out.append({"pixels": (obs["pixels"], nxt["pixels"]), "proprio": (obs["proprio"], nxt["proprio"]),
                    "action": model.normalize_actions(torch.tensor(acts.reshape(-1)))})
        obs = nxt
    return out


def main() -> None:
    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI sets it
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="dataset dir or states-only test .npz")
    p.add_argument("--shift", default="dark")
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--chunks", type=int, default=8)
    args = p.parse_args()
    model, payload = load_checkpoint(args.checkpoint)
    split = load_goal_split(args.data)
    env = PushObjEnv("T", shift=args.shift, **trained_physics(payload))  # the physics the model was trained in
    data = [chunks(model, split, env, i, args.chunks) for i in range(args.episodes)]
    rows = {}
    for name, kw in CONFIGS.items():
        adapter = Adapter(model, args.episodes, AdaptConfig(**{"preset": "predlast+enclast", **kw}))
        before, after, new = [], [], []
        for k in range(args.chunks):
            recs = adapter.observe(list(range(args.episodes)), [d[k] for d in data])
            before += [r["loss_before"] for r in recs]
            after += [r["loss_after"] for r in recs]
            new.append(round(float(np.mean([r["new_loss_before"] for r in recs])), 4))
        rows[name] = {"buffer_loss_before": round(float(np.mean(before)), 4),
                      "buffer_loss_after": round(float(np.mean(after)), 4), "new_transition_loss_per_step": new}
    report("adaptation_probe", {"checkpoint": args.checkpoint, "shift": args.shift, "configs": rows})


if __name__ == "__main__":
    main()
