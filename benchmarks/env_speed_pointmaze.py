"""PointMaze env steps per second (5 MuJoCo steps + 64 px render), and physics alone, per setting.

Usage: python benchmarks/env_speed_pointmaze.py [--steps 5000] [--repeats 5]
Target: >= 5,000 steps/s with the render on a 2-core CPU.
"""
from __future__ import annotations

import numpy as np

from adajepa_mini.envs.layouts import diverse_layouts
from adajepa_mini.envs.pointmaze import PointMazeEnv
from common import env_speed_args, env_steps_per_second, report

TARGET = 5000


def main() -> None:
    args = env_speed_args(__doc__)
    settings = {"medium": {}, "medium_low_mass": {"mass_scale": 0.2}, "medium_high_damping": {"damping_scale": 20.0},
                "diverse_train_0": {"maze": diverse_layouts()[0][0]}}
    actions = np.random.default_rng(0).uniform(-1, 1, (args.steps, 2))
    with_render, physics = {}, {}
    for name, kwargs in settings.items():
        env = PointMazeEnv(image_size=args.image_size, **kwargs)
        with_render[name] = round(env_steps_per_second(env, actions, args.repeats))
        physics[name] = round(env_steps_per_second(env, actions, args.repeats, step=env.simulate))
    report("env_speed_pointmaze", {"image_size": args.image_size, "steps_per_s": with_render,
                                   "physics_only_steps_per_s": physics, "target_steps_per_s": TARGET,
                                   "meets_target": all(r >= TARGET for r in with_render.values())})


if __name__ == "__main__":
    main()
