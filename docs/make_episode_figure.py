"""Draw the README's picture: one PushT episode under a visual shift, frozen vs adaptive, side by side.

``python docs/make_episode_figure.py`` (about 20 s on one CPU thread) runs the shipped
``adajepa_mini/checkpoints/pusht.pt`` twice on the same start and goal through ``mpc.run_episodes``, once
frozen and once with the default test-time adaptation (``AdaptConfig()``: the paper's loop, predlast+enclast,
recent5, U=1, no gate), and writes ``docs/episode.png``. The default episode (shift ``dark``, GD planner,
evaluation seed 1, episode 41) is one of the 12 of 150 in ``results/pusht/dark_gd.json`` that the adapted
model solves and the frozen one does not (2 went the other way); run alone it ends as it did there (solved
after 7 MPC steps), although batched and single planning agree only up to float rounding.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from adajepa_mini.adaptation import AdaptConfig, make_adapter_factory  # noqa: E402
from adajepa_mini.checkpoint import load_checkpoint  # noqa: E402
from adajepa_mini.envs import PushObjEnv  # noqa: E402
from adajepa_mini.evaluation import EvalConfig, make_problems  # noqa: E402
from adajepa_mini.mpc import EpisodeRecord, MPCConfig, run_episodes  # noqa: E402
from adajepa_mini.reports import ADAPTED_COLOUR, FROZEN_COLOUR  # noqa: E402
from adajepa_mini.settings import set_threads  # noqa: E402
from adajepa_mini.shipped import default_goal_source, shipped_path  # noqa: E402
from adajepa_mini.storage import atomic_write_figure  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PANEL_PX = 160
"""size of the clean renders of the true state"""
GOAL_RGB = (255.0, 140.0, 0.0)
"""the goal pose is drawn translucent orange (the light-green T is the table's fixed anchor)"""


def run(model, problem, mpc: MPCConfig, adapter=None) -> EpisodeRecord:
    """Run one episode to its end and return its record."""
    record = None
    for ev in run_episodes(model, [problem], mpc, adapter):
        record = ev.episodes[0]
    return record


def ghost(env: PushObjEnv, state, goal) -> np.ndarray:
    """A clean render of ``state`` with the goal pose drawn translucent over it."""
    now, target = env.render_state(np.asarray(state), clean=True), env.render_state(np.asarray(goal), clean=True)
    changed = (target != env.render_state(np.array([-99.0, -99.0, -999.0, -999.0, 0, 0, 0]), clean=True)).any(-1)
    out = now.astype(float)
    out[changed] = 0.55 * out[changed] + 0.45 * np.array(GOAL_RGB)
    return out.astype(np.uint8)


def figure(records: dict[str, EpisodeRecord], shape: str, shift: str, columns: list[int]):
    """Rows: frozen, adaptive; columns: the start and goal images as the model sees them (shift applied),
    the true state at MPC steps ``columns`` (goal pose in orange), and the distance to the goal and
    prediction error per MPC step."""
    env = PushObjEnv(shape=shape, image_size=PANEL_PX)
    view = PushObjEnv(shape=shape, shift=shift)  # what the model sees (64 px, shift applied)
    names = list(records)
    colours = {names[0]: FROZEN_COLOUR, names[1]: ADAPTED_COLOUR}
    fig = plt.figure(figsize=(2.0 * (len(columns) + 1) + 4.2, 4.6))
    grid = fig.add_gridspec(2, len(columns) + 2, width_ratios=[1] * (len(columns) + 1) + [2.1])
    for row, name in enumerate(names):
        rec = records[name]
        ax = fig.add_subplot(grid[row, 0])
        what, state = ("start", rec.start_state) if row == 0 else ("goal", rec.goal_state)
        ax.imshow(view.render_state(np.asarray(state)), interpolation="nearest")
        ax.set_title(f"{what}, as the model sees it", fontsize=9)
        ax.set_ylabel(name, color=colours[name], fontsize=11, fontweight="bold")
        ax.set_xticks([]), ax.set_yticks([])
        for col, step in enumerate(columns, start=1):
            ax = fig.add_subplot(grid[row, col])
            k = min(step, rec.mpc_steps)
            state = rec.start_state if k == 0 else rec.steps[k - 1].state
            ax.imshow(ghost(env, state, rec.goal_state))
            solved = k > 0 and rec.steps[k - 1].success
            ax.set_title(f"step {k}" + (" - solved" if solved else ""), fontsize=9,
                         color=colours[name] if solved else "black")
            ax.set_xticks([]), ax.set_yticks([])
            for s in ax.spines.values():
                s.set_edgecolor(colours[name]), s.set_linewidth(2 if solved else 0.5)
    dist = fig.add_subplot(grid[0, -1])
    err = fig.add_subplot(grid[1, -1])
    for name, rec in records.items():
        goal = np.array(rec.goal_state)
        states = np.array([rec.start_state] + [s.state for s in rec.steps])
        dist.plot(np.linalg.norm(states[:, :4] - goal[:4], axis=1), "o-", ms=3, color=colours[name], label=name)
        err.plot(range(1, len(rec.steps) + 1), [s.pred_error for s in rec.steps], "o-", ms=3, color=colours[name],
                 label=name)
    dist.axhline(20, color="gray", lw=0.8, ls="--")
    dist.set(ylabel="agent+block error (px)", title="distance to the goal (success < 20 px)")
    err.set(xlabel="MPC step", ylabel="latent MSE", title="prediction error of the executed chunk")
    dist.legend(fontsize=8)
    for ax in (dist, err):
        ax.title.set_fontsize(9)
    fig.suptitle(f"PushT under the '{shift}' shift, shipped pusht.pt, GD planner: frozen world model (top) vs "
                 "AdaJEPA test-time adaptation (bottom), same start and goal (orange)", fontsize=11)
    return fig


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=str(shipped_path("pusht.pt")))
    ap.add_argument("--shape", default="T")
    ap.add_argument("--shift", default="dark")
    ap.add_argument("--planner", default="gd", help="cem or gd")
    ap.add_argument("--seed", type=int, default=1, help="evaluation seed (its 50 start/goal pairs)")
    ap.add_argument("--index", type=int, default=41, help="episode of that seed")
    ap.add_argument("--max-steps", type=int, default=20)
    ap.add_argument("--columns", default="0,2,4,7,20", help="MPC steps to draw")
    ap.add_argument("--out", default=str(REPO / "docs" / "episode.png"))
    args = ap.parse_args(argv)
    set_threads()
    model, payload = load_checkpoint(args.checkpoint)
    mpc = MPCConfig(planner=args.planner, max_steps=args.max_steps)
    cfg = EvalConfig(checkpoint=args.checkpoint, shape=args.shape, shift=args.shift, episodes=50,
                     seeds=(args.seed,), mpc=mpc)
    cfg.validate()
    data = default_goal_source(args.checkpoint, payload)
    records = {}
    for name, factory in (("frozen", None), ("adaptive", make_adapter_factory(AdaptConfig()))):
        problems = make_problems(cfg, data)  # fresh envs per run, the same starts and goals
        if not 0 <= args.index < len(problems):
            raise ValueError(f"--index {args.index} is out of range: valid 0..{len(problems) - 1}")
        records[name] = run(model, problems[args.index], mpc, factory(model, 1) if factory else None)
        print(f"{name}: success {records[name].success} after {records[name].mpc_steps} MPC steps")
    columns = [min(int(c), args.max_steps) for c in args.columns.split(",")]
    atomic_write_figure(figure(records, args.shape, args.shift, columns), args.out, dpi=80)
    print(f"wrote {args.out}")
    return Path(args.out)


if __name__ == "__main__":
    main()
