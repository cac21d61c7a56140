"""Env steps per second (10 physics substeps + 64 px render) for PushObj shapes.

Usage: python benchmarks/env_speed.py [--steps 5000] [--repeats 5]
Target: >= 10,000 steps/s on a 2-core CPU.
"""
from __future__ import annotations

import numpy as np

from adajepa_mini.envs import PushObjEnv
from common import env_speed_args, env_steps_per_second, report


def steps_per_second(shape: str, steps: int, repeats: int, image_size: int) -> float:
    actions = np.random.default_rng(0).normal(0, 0.2, (steps, 2)).clip(-1, 1)
    return env_steps_per_second(PushObjEnv(shape=shape, image_size=image_size), actions, repeats)


def main() -> None:
    args = env_speed_args(__doc__)
    rates = {s: round(steps_per_second(s, args.steps, args.repeats, args.image_size)) for s in ("T", "+")}
    report("env_speed", {"image_size": args.image_size, "steps_per_s": rates, "target_steps_per_s": 10000,
                         "meets_target": all(r >= 10000 for r in rates.values())})


if __name__ == "__main__":
    main()
