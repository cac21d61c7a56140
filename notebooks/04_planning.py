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
# # 4. Planning with MPC in latent space
#
# **Time on a 2-core CPU:** full mode about 1 minute with the shipped checkpoint
# `adajepa_mini/checkpoints/pusht.pt` (one CEM and one GD episode of up to 20 MPC steps, then 10 frozen
# CEM episodes); add about 10 minutes the first time if the checkpoint is not there (the `quick` recipe is
# trained instead). Quick mode (`ADAJEPA_QUICK=1`): about 20 seconds with a tiny model and tiny planners,
# whose results mean nothing.

# %%
import os

QUICK = os.environ.get("ADAJEPA_QUICK") == "1"
EPISODES = 2 if QUICK else 10   # fewer than evaluate's EvalConfig().episodes, to stay fast

import matplotlib.pyplot as plt
from IPython.display import Markdown, display

from adajepa_mini import figures, inspection, notebook, reports
from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.mpc import MPCConfig, collect_records
from adajepa_mini.planning import GDConfig

notebook.setup()  # torch threads: $ADAJEPA_THREADS or 1, as the CLI sets them

MAX_STEPS = 3 if QUICK else MPCConfig().max_steps   # quick mode: 3, enough to run the loop
CEM = notebook.notebook_cem(QUICK)                # the library's CEMConfig(); quick mode: tiny
GD = GDConfig(steps=5) if QUICK else GDConfig()  # the library's GDConfig(); quick mode: 5 steps
print("CEM:", CEM, "\nGD:", GD)
nm = notebook.notebook_model(QUICK)
model, _ = load_checkpoint(nm.checkpoint)
print("model:", nm.source)

# %% [markdown]
# ## The latent cost
# The goal image and goal proprio are encoded once. A plan (5 model steps = 25 env steps of actions) is
# scored by rolling the predictor forward and comparing the imagined latents with the goal latent:
# MSE on the visual part + alpha x MSE on the proprio part, either on the last latent (`last`) or a 2^t
# weighted mean over all of them (`all`); `staged` uses `last` for the first 5 MPC steps, then `all`.

# %%
problems = notebook.notebook_problems(nm, EPISODES)
figures.plot_goals([p.goal for p in problems]);

# %%
costs = inspection.start_goal_costs(model, problems[0].goal, mode="last")
print({k: round(v, 4) for k, v in costs.items()})
assert costs["goal vs goal"] < 1e-6 < costs["start vs goal"]

# %% [markdown]
# ## CEM and GD on the same episode
# **CEM** samples action sequences around a mean, keeps the best (elite) ones and refits the mean and std.
# **GD** differentiates the cost through the predictor and takes Adam steps on the actions. After each
# plan the first model step (5 env actions) is executed in the real simulator, then we replan (MPC).

# %%
traces = {"CEM": inspection.trace_episode(model, problems[:1], MPCConfig(planner="cem", max_steps=MAX_STEPS, cem=CEM)),
          "GD": inspection.trace_episode(model, problems[:1], MPCConfig(planner="gd", max_steps=MAX_STEPS, gd=GD))}
figures.plot_cost_curves(traces);

# %%
figures.plot_paths({name: t["records"][0] for name, t in traces.items()});

# %% [markdown]
# ## Success of the frozen model
# The frozen model plans with CEM on a few held-out problems; the curve counts an episode as solved at
# the first MPC step where the true state meets the success criterion.

# %%
mpc = MPCConfig(planner="cem", max_steps=MAX_STEPS, cem=CEM)
frozen = collect_records(model, problems, mpc)
display(Markdown(reports.markdown_table(reports.summary_rows({"frozen (CEM)": frozen}))))
figures.plot_cumulative({"frozen (CEM)": frozen}, MAX_STEPS, "Frozen world model, CEM");

# %%
assert len(frozen) == EPISODES and all(1 <= r.mpc_steps <= MAX_STEPS for r in frozen)
