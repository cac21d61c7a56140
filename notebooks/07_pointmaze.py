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
# # 7. PointMaze: dynamics shifts and unseen layouts
#
# **Time on a 2-core CPU:** full mode about 2 minutes with the two shipped PointMaze checkpoints (10
# medium-maze episodes under damping 50 and 10 on the held-out layouts, frozen and adapted, GD, up to 20 MPC
# steps, and one paired episode for the widget); add about 12 + 40 minutes the first time if the
# checkpoints are missing (`recipe pointmaze` and `recipe pointmaze_diverse` are trained). Quick mode
# (`ADAJEPA_QUICK=1`): about 10 seconds (two tiny models trained on 24 trajectories each, 2 episodes of 3
# MPC steps; the numbers mean nothing).
#
# PushT and PushObj shift what the camera sees; here the *physics* changes. A force-driven ball rolls
# through a maze (MuJoCo, `adajepa_mini/PointMaze-v0`); at test time it is lighter (`mass_scale`) or
# more damped (`damping_scale`) than in the training data, while the pictures stay the same. The second
# setting is a maze the model never saw. The reference for everything below is
# [docs/pointmaze.md](../docs/pointmaze.md).

# %%
import os

QUICK = os.environ.get("ADAJEPA_QUICK") == "1"
EPISODES = 2 if QUICK else 10   # fewer than evaluate's EvalConfig().episodes, to stay fast
SEED = 100                      # the tuning seed: the first episodes of the tuning tables at the end

import gymnasium as gym
import ipywidgets as widgets
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

from adajepa_mini import figures, inspection, notebook, reports
from adajepa_mini.adaptation import AdaptConfig, make_adapter_factory
from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.envs import PLANNING_OBJECTIVES
from adajepa_mini.envs.layouts import MEDIUM_MAZE, diverse_layouts
from adajepa_mini.maze_exploration import collect_maze_rollouts
from adajepa_mini.mpc import MPCConfig, collect_records
from adajepa_mini.planning import GDConfig

notebook.setup()  # torch threads: $ADAJEPA_THREADS or 1, as the CLI sets them

MAX_STEPS = 3 if QUICK else MPCConfig().max_steps   # quick mode: 3, enough to run the loop
mpc = MPCConfig(planner="gd", max_steps=MAX_STEPS, gd=GDConfig(steps=10) if QUICK else GDConfig())
PANELS = min(3, EPISODES)                            # paired-path panels per setting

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
# setting trains on 25 generated 8x8 layouts and tests on 5 others (`diverse_layouts()`): 10 goals per
# held-out layout, the goal 3-5 cells from the start by the shortest path.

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
# - The light ball accelerates 5 times as fast and goes farther. Each velocity component is clipped to 5
#   at the start of every env step, so its extra speed never builds up beyond one step's push; what
#   changes is how fast it gets there and how hard it is to stop, which a model of the default ball
#   gets wrong.
# - Under damping the ball levels off far below the clip (near force / damping), so the same actions
#   cover much less ground, and a plan made for the training physics falls short.

# %%
demo = inspection.maze_shift_demo({"default": (1.0, 1.0), "mass 0.2": (0.2, 1.0), "damping 20": (1.0, 20.0),
                                   "damping 50": (1.0, 50.0)}, steps=40, seed=3)
figures.plot_maze_shift_demo(demo);
print({k: round(float(np.abs(np.diff(s[:, :2], axis=0)).sum()), 2) for k, s in demo["states"].items()},
      "cells travelled (|dx| + |dy|)")

# %% [markdown]
# ## The offline data
# `collect --env pointmaze --maze medium` rolls out smooth random forces (an AR(1) process per axis) on
# the default physics: no goals, no rewards. The medium-maze model saw 1,000 such trajectories of 100
# steps; the diverse model 2,000 on the 25 training layouts (`--maze diverse`, 80 per layout, the held-out
# 5 never). Here a handful, collected in a second.

# %%
rollouts = collect_maze_rollouts([MEDIUM_MAZE], trajectories=4, steps=100, seed=0, progress=False)
figures.plot_maze_paths(MEDIUM_MAZE, {f"trajectory {i}": s for i, s in enumerate(rollouts["states"])},
                        title="4 exploration trajectories (100 steps each)");
print(f"ball on a wall in {100 * (rollouts['contacts'] > 0).mean():.0f}% of the steps")

# %% [markdown]
# ## The models
# The PushObj world model unchanged (64 px RGB + proprio, 10-D action chunks of 5 forces), twice:
# `python -m adajepa_mini recipe pointmaze` (the medium maze, 12 minutes on one thread) and `recipe
# pointmaze_diverse` (the 25 training layouts, about 40 minutes on a loaded core), shipped as
# `adajepa_mini/checkpoints/pointmaze.pt` and `pointmaze_diverse.pt` without decoder or goal set: the goals
# come from the generators. Quick mode trains two tiny models instead.
#
# Each task plans with the paper's latent goal cost (`envs.PLANNING_OBJECTIVES`, used wherever
# `MPCConfig.cost_mode` / `alpha` are left None): on the medium maze the distance of every predicted step
# to the goal in the image latents only (alpha 0), on the diverse layouts with the proprio part too (alpha 1).

# %%
models = {}
for name in ("pointmaze", "pointmaze_diverse"):
    nm = notebook.notebook_model(QUICK, name)
    model, payload = load_checkpoint(nm.checkpoint)
    last = payload["metrics"]["epochs"][-1]
    print(f"{name}: {nm.source} | trained on {payload['dataset']['path']} (maze {payload['dataset']['maze']}) | "
          f"val_pred {last['val_pred']:.4f} (copying the last latent: {last['val_copy_last']:.4f})")
    models[name] = (nm, model)
print("planning objective (cost mode, alpha):", {k: v for k, v in PLANNING_OBJECTIVES.items() if k != "pushobj"})

# %% [markdown]
# ## Frozen vs adaptive under high damping
# The same medium-maze tasks (seed 100: start and goal more than 3 cells apart) for both runs, each in an
# env whose joint damping is 50 times the training data's (the setting where adaptation wins most back on
# seeds 0-2: 34 -> 54%; low mass, the paper's other shift, does not hurt the frozen model here); GD
# planner; the library's default adaptation (`AdaptConfig()`:
# `predlast+enclast`, a recent-5 buffer, one Adam step after every MPC step, as in the paper). Paired:
# the only difference is the adapter.

# %%
nm, model = models["pointmaze"]
adapt_cfg = AdaptConfig()
problems = notebook.notebook_problems(nm, EPISODES, seed=SEED, maze="medium", damping_scale=50.0)
results = {"frozen": collect_records(model, problems, mpc),
           adapt_cfg.preset: collect_records(model, problems, mpc, make_adapter_factory(adapt_cfg)(model, len(problems)))}
display(Markdown(reports.markdown_table(reports.summary_rows(results))))
figures.plot_cumulative(results, MAX_STEPS, f"PointMaze medium, damping 50, GD: frozen vs {adapt_cfg.preset}");

# %% [markdown]
# (The position error is in maze cells here.) Which episodes changed, and how many MPC steps updated the
# weights (all of them: the paper's loop has no gate):

# %%
def paired_summary(results: dict) -> None:
    """Per episode (frozen, adapted) success, and the share of MPC steps whose update was applied."""
    frozen, adapted = results.values()
    print("(frozen, adapted) success per episode:",
          [("yes" if f.success else "no", "yes" if a.success else "no") for f, a in zip(frozen, adapted)])
    steps = [s for r in adapted for s in r.steps if s.adapt]
    print(f"the weights were updated in {np.mean([bool(s.adapt['updated']) for s in steps]):.0%} of "
          f"{len(steps)} MPC steps")

paired_summary(results)

# %% [markdown]
# The paths, as the paper's trajectory panels (`inspection.maze_episode_panels`, the figure of `tables
# maze-paths`): the episodes only the adapted model solved first, then those only the frozen one solved.
# The square is the common start, the star the goal with its success radius; one point per MPC step.

# %%
figures.plot_maze_episode_panels(inspection.maze_episode_panels(*results.values(), adapt_cfg.preset, PANELS),
                                 f"PointMaze medium, damping 50, GD: frozen vs {adapt_cfg.preset}");

# %% [markdown]
# ## Frozen vs adaptive on unseen layouts
# The diverse model on the 5 held-out layouts (`maze="heldout"`: the episodes go round the layouts, so 10
# are 2 per layout), default physics. The paper's best preset here is `predfirst+enclast` (the predictor's
# first layer and the encoder's last adapt); the rest is the default loop.

# %%
nm_div, model_div = models["pointmaze_diverse"]
unseen_cfg = AdaptConfig(preset="predfirst+enclast")
unseen_problems = notebook.notebook_problems(nm_div, EPISODES, seed=SEED, maze="heldout")
unseen = {"frozen": collect_records(model_div, unseen_problems, mpc),
          unseen_cfg.preset: collect_records(model_div, unseen_problems, mpc,
                                             make_adapter_factory(unseen_cfg)(model_div, len(unseen_problems)))}
display(Markdown(reports.markdown_table(reports.summary_rows(unseen))))
paired_summary(unseen)
figures.plot_cumulative(unseen, MAX_STEPS, f"PointMaze held-out layouts, GD: frozen vs {unseen_cfg.preset}");

# %%
figures.plot_maze_episode_panels(inspection.maze_episode_panels(*unseen.values(), unseen_cfg.preset, PANELS),
                                 f"PointMaze held-out layouts, GD: frozen vs {unseen_cfg.preset}");

# %% [markdown]
# ## Try a shift: mass and damping scale
# Pick the ball's mass and damping scale and one of the medium-maze episodes above, press **Run**: the
# same actions under the default and the chosen physics (left), then that episode re-run frozen and with
# the default adaptation under the chosen physics (right). One paired episode takes a few seconds.

# %%
out = widgets.Output()

def run_paired(mass_scale: float = 1.0, damping_scale: float = 50.0, episode: int = 0) -> dict:
    """One medium-maze problem (seed SEED, this episode) under these dynamics, frozen and adapted; draws the
    same-actions demo and both paths. Returns {method: [its EpisodeRecord]}."""
    one = notebook.notebook_problems(nm, episode + 1, seed=SEED, maze="medium", mass_scale=mass_scale,
                                     damping_scale=damping_scale)[episode:]
    pair = {"frozen": collect_records(model, one, mpc),
            adapt_cfg.preset: collect_records(model, one, mpc, make_adapter_factory(adapt_cfg)(model, 1))}
    shifted = f"mass {mass_scale:g}, damping {damping_scale:g}"
    with out:
        out.clear_output(wait=True)
        figures.plot_maze_shift_demo(inspection.maze_shift_demo({"default": (1.0, 1.0), shifted: (mass_scale,
                                                                 damping_scale)}, steps=40, seed=3))
        figures.plot_maze_episode_panels(inspection.maze_episode_panels(*pair.values(), adapt_cfg.preset, 1),
                                         f"PointMaze medium, {shifted}, GD", cols=1)
        plt.show()
    return pair

mass_w = widgets.FloatLogSlider(value=1.0, base=10, min=-1, max=1, step=0.1, description="mass scale")
damping_w = widgets.FloatSlider(value=50.0, min=0.0, max=100.0, step=1.0, description="damping scale")
episode_w = widgets.IntSlider(value=0, min=0, max=EPISODES - 1, description="episode")
button = widgets.Button(description="Run", button_style="primary")
button.on_click(lambda _: run_paired(mass_w.value, damping_w.value, episode_w.value))
display(widgets.VBox([widgets.HBox([mass_w, damping_w]), widgets.HBox([episode_w, button]), out]))

# %% [markdown]
# Headless (and as a starting point): the callback called directly, on the first episode where frozen and
# adapted disagree above, under damping 50.

# %%
differs = next((k for k, (f, a) in enumerate(zip(*results.values())) if f.success != a.success), 0)
pair = run_paired(1.0, 50.0, differs)
assert all(len(r) == 1 and r[0].index == differs for r in pair.values())

# %% [markdown]
# ## Table 1 at this scale (seeds 0-2 x 50 episodes)
# From `results/pointmaze/` (one `compare` run per row, GD unless marked, the paper's objective and loop as
# above; commands in each table; discussion in `docs/pointmaze.md`). Success %, only adapted / only frozen
# solved in brackets:
#
# | setting | frozen | predlast+enclast | predfirst+enclast |
# |---|---|---|---|
# | medium maze | 76.0 | 73.3 (6 / 10) | 78.7 (9 / 5) |
# | low mass 0.2 | 77.3 | 76.0 (7 / 9) | 76.0 (10 / 12) |
# | high damping 20 | 59.3 | 69.3 (18 / 3) | 73.3 (25 / 4) |
# | damping 50 | 34.0 | 54.0 (31 / 1) | 52.0 (30 / 3) |
# | unseen layouts | 55.3 | 88.0 (51 / 2) | 88.0 (51 / 2) |
# | medium maze, CEM | 76.0 | 78.0 (6 / 3) | 82.7 (12 / 2) |
# | damping 50, CEM | 50.0 | 63.3 (22 / 2) | 62.0 (21 / 3) |
# | unseen layouts, CEM | 50.7 | 90.7 (61 / 1) | 88.0 (58 / 2) |
#
# - **Where the frozen model is hurt, adaptation wins much of it back**: all of damping 20's 17 points, 20
#   of damping 50's 42, and on the unseen layouts 33 points (51 episodes only the adapted agent solves, 2
#   the other way).
# - **Where it is not hurt, adaptation ties**: the medium maze, and low mass, which the velocity clip hides
#   (a light ball soon moves at the clipped speed the model expects).
# - The tuning seed (100, 20 episodes each, `results/pointmaze_tuning2/`, shown below too) read low mass as
#   +20 and damping 20 as -5 / -10: at 20 episodes a 95% interval is about +-20 points wide.

# %%
for md in notebook.result_tables("pointmaze/*_gd.md") + notebook.result_tables("pointmaze_tuning2/*.md"):
    display(Markdown(f"**{md.parent.name}/{md.stem}**\n\n" + md.read_text()))

# %%
assert all(nm.env == "pointmaze" for nm, _ in models.values())
assert all(len(r) == EPISODES for r in (*results.values(), *unseen.values()))
assert {p.goal.shape for p in unseen_problems} <= {f"heldout{k}" for k in range(len(held_out))}
assert all(p.env.damping_scale == 50.0 for p in problems)
assert set(demo["states"]) == {"default", "mass 0.2", "damping 20", "damping 50"}
