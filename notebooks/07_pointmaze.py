# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.6
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 7. PointMaze: dynamics shifts
#
# **Time on a 2-core CPU:** full mode about 1 minute with the shipped PointMaze checkpoint (10 medium-maze
# episodes under damping 50, frozen and adapted, GD, up to 20 MPC steps); add about 12 minutes the first
# time if the checkpoint is missing (`recipe pointmaze` is trained). Quick mode (`ADAJEPA_QUICK=1`): about
# 10 seconds (a tiny model trained on 24 trajectories, 2 episodes of 3 MPC steps; the numbers mean nothing).
#
# PushT and PushObj shift what the camera sees; here the *physics* changes. A force-driven ball rolls
# through a maze (MuJoCo, `adajepa_mini/PointMaze-v0`); at test time it is lighter (`mass_scale`) or
# more damped (`damping_scale`) than in the training data, while the pictures stay the same. The
# reference for everything below is [docs/pointmaze.md](../docs/pointmaze.md).

# %%
import os

QUICK = os.environ.get("ADAJEPA_QUICK") == "1"
EPISODES = 2 if QUICK else 10   # fewer than evaluate's EvalConfig().episodes, to stay fast
SEED = 100                      # a tuning seed: the first episodes of docs/pointmaze.md's damping-50 row

import gymnasium as gym
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, Markdown, display

from adajepa_mini import figures, inspection, notebook, reports
from adajepa_mini.adaptation import AdaptConfig, make_adapter_factory
from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.envs.layouts import MEDIUM_MAZE, diverse_layouts
from adajepa_mini.maze_exploration import collect_maze_rollouts
from adajepa_mini.mpc import MPCConfig, collect_records
from adajepa_mini.planning import GDConfig

notebook.setup()  # torch threads: $ADAJEPA_THREADS or 1, as the CLI sets them

MAX_STEPS = 3 if QUICK else MPCConfig().max_steps   # quick mode: 3, enough to run the loop
mpc = MPCConfig(planner="gd", max_steps=MAX_STEPS, gd=GDConfig(steps=10) if QUICK else GDConfig())

# %% [markdown]
# ## The env and its observation
# The observation is a 64 px top-down picture (floor, walls, ball; nothing shows the goal) plus the
# proprio vector (x, y, vx, vy). Actions are 2-D forces in [-1, 1]; one env step is 5 physics steps
# (20 Hz). Success: the ball within 0.5 cells of the goal.

# %%
env = gym.make("adajepa_mini/PointMaze-v0", maze="medium")
obs, info = env.reset(seed=0)
print("pixels", obs["pixels"].shape, obs["pixels"].dtype, "| proprio (x, y, vx, vy)", obs["proprio"])
plt.imshow(obs["pixels"]); plt.axis("off"); plt.title("PointMaze medium, 64 px");

# %% [markdown]
# ## Mazes: the medium maze and the diverse layouts
# The dynamics shifts are measured on gymnasium-robotics' medium maze (26 open cells). The unseen-layout
# setting trains on 25 generated 8x8 layouts and tests on 5 others (`diverse_layouts()`).

# %%
train_layouts, held_out = diverse_layouts()
figures.plot_maze_layouts({"medium": MEDIUM_MAZE, **{f"train {i}": l for i, l in enumerate(train_layouts[:11])}},
                          title="The medium maze and the first 11 of the 25 training layouts");
figures.plot_maze_layouts({f"held-out {i}": l for i, l in enumerate(held_out)}, cols=5,
                          title="The 5 held-out layouts (never explored in training)");

# %% [markdown]
# ## What the dynamics shifts do
# The same force sequence (smooth random forces, as in the data) from the same start, under the default
# physics, low mass (0.2, the paper's level) and high damping (20, the paper's level, and 50).
#
# - The light ball accelerates 5 times as fast and goes farther. But each velocity component is clipped
#   to 5 at the start of every env step, so its extra speed never builds up beyond one step's push, and
#   at the near-full forces a planner uses the default ball runs at the clip too. In the tuning runs
#   below this **hides low mass**: the frozen model plans as well as on clean physics.
# - Damping is not hidden: the ball levels off far below the clip (near force / damping), so the same
#   actions cover much less ground, and a plan made for the training physics falls short.

# %%
demo = inspection.maze_shift_demo({"default": (1.0, 1.0), "mass 0.2": (0.2, 1.0), "damping 20": (1.0, 20.0),
                                   "damping 50": (1.0, 50.0)}, steps=40, seed=3)
figures.plot_maze_shift_demo(demo);
print({k: round(float(np.abs(np.diff(s[:, :2], axis=0)).sum()), 2) for k, s in demo["states"].items()},
      "cells travelled (|dx| + |dy|)")

# %% [markdown]
# ## The offline data
# `collect --env pointmaze --maze medium` rolls out smooth random forces (an AR(1) process per axis) on
# the default physics: no goals, no rewards. The shipped model saw 1,000 such trajectories of 100 steps.
# Here a handful, collected in a second.

# %%
rollouts = collect_maze_rollouts([MEDIUM_MAZE], trajectories=4, steps=100, seed=0, progress=False)
figures.plot_maze_paths(MEDIUM_MAZE, {f"trajectory {i}": s for i, s in enumerate(rollouts["states"])},
                        title="4 exploration trajectories (100 steps each)");
print(f"ball on a wall in {100 * (rollouts['contacts'] > 0).mean():.0f}% of the steps")

# %% [markdown]
# ## The model
# The PushObj world model unchanged (64 px RGB + proprio, 10-D action chunks of 5 forces), trained by
# `python -m adajepa_mini recipe pointmaze` (12 minutes on one thread) and shipped as
# `adajepa_mini/checkpoints/pointmaze.pt` without decoder or goal set: the goals come from the
# generators. Quick mode trains a tiny model instead.

# %%
nm = notebook.notebook_model(QUICK, "pointmaze")
model, payload = load_checkpoint(nm.checkpoint)
last = payload["metrics"]["epochs"][-1]
print("model:", nm.source, "| trained on", payload["dataset"]["path"], f"({payload['dataset']['maze']} maze)")
print(f"val_pred {last['val_pred']:.4f} (copying the last latent: {last['val_copy_last']:.4f})")

# %% [markdown]
# ## Frozen vs adaptive under damping 50
# The same medium-maze tasks (seed 100: start and goal more than 3 cells apart) for both runs, each in
# an env with 50 times the joint damping; GD planner; the library's default adaptation
# (`predlast+enclast`, an update after every MPC step as in the paper). Paired: the only difference is the
# adapter.

# %%
problems = notebook.notebook_problems(nm, EPISODES, seed=SEED, maze="medium", damping_scale=50.0)
adapt_cfg = AdaptConfig()
results = {"frozen": collect_records(model, problems, mpc),
           "adapted": collect_records(model, problems, mpc, make_adapter_factory(adapt_cfg)(model, len(problems)))}
display(Markdown(reports.markdown_table(reports.summary_rows(results))))
figures.plot_cumulative(results, MAX_STEPS, f"PointMaze medium, damping 50, GD: frozen vs {adapt_cfg.preset}");

# %% [markdown]
# (The position error is in maze cells here.) Which episodes changed, and how many MPC steps updated the
# weights (all of them: no gate):

# %%
paired = [("yes" if f.success else "no", "yes" if a.success else "no") for f, a in zip(*results.values())]
print("(frozen, adapted) success per episode:", paired)
steps = [s for r in results["adapted"] for s in r.steps if s.adapt]
print(f"the weights were updated in {np.mean([bool(s.adapt['updated']) for s in steps]):.0%} of {len(steps)} MPC steps")

# %%
i = next((k for k, (f, a) in enumerate(zip(*results.values())) if a.success and not f.success), 0)
figures.plot_maze_paths(problems[i].env.layout, {k: inspection.episode_path(r[i]) for k, r in results.items()},
                        goal=problems[i].goal.goal_state, title=f"Episode {i}: one point per MPC step");

# %% [markdown]
# ## What the tuning runs showed (20 episodes, seed 100)
# From `results/pointmaze_tuning/` (one `compare` run per row; commands in each table, discussion in
# [docs/pointmaze.md](../docs/pointmaze.md#frozen-vs-adapted-a-first-look-tuning-seed)):
#
# - **Low mass is hidden by the velocity clip.** At mass 0.2 the frozen model's first-step prediction
#   error is 16 times the clean one and the adapter updates in 81% of the steps, yet success does not
#   drop (frozen 80%, clean 65%), so there is nothing to recover.
# - **Damping 50 is where adaptation helps here**: frozen 25%, adapted 50% (5 episodes only adapted
#   solves, none the other way; McNemar p 0.06). The oracle on the true simulator solves 60%, so part of
#   the drop is the slower ball, not the model. At the paper's damping 20 the gain is one episode.
# - **The gate barely opens under damping**: the slow ball's velocity is in the proprio, so its states
#   look valid and the prediction error hardly rises (0.037 vs 0.015 clean); the gate (tuned on PushObj's
#   visual shifts) passes only 6% (damping 20) and 18% (damping 50) of the updates.

# %%
for md in notebook.result_tables("pointmaze_tuning/*_gd_seed100.md"):
    display(Markdown(f"**{md.stem}**\n\n" + md.read_text()))
png = notebook.REPO / "results" / "pointmaze_tuning" / "medium_damping50_gd_seed100.png"
if png.exists():
    display(Image(filename=str(png)))

# %%
assert nm.env == "pointmaze" and all(len(r) == EPISODES for r in results.values())
assert set(demo["states"]) == {"default", "mass 0.2", "damping 20", "damping 50"}
