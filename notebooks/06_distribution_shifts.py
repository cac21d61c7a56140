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
# # 6. Distribution shifts: visual corruptions and unseen shapes
#
# **Time on a 2-core CPU:** full mode about 10 minutes with the shipped PushT checkpoint (4 visual
# shifts x frozen/adapted/norm-only x 10 problems of up to 20 CEM MPC steps, plus a small unseen-shape run); add
# about 10 minutes the first time if no checkpoint is shipped (the `quick` recipe is trained). Quick mode
# (`ADAJEPA_QUICK=1`): about 30 seconds (one shift, 2 problems, tiny CEM; the numbers mean nothing).
#
# The world model was trained on clean frames. At test time the camera changes (blur, noise, darkness,
# colours) while the physics stays the same, so the frozen model's latents drift. AdaJEPA adapts on the
# prediction loss of what it actually observes. Two arms adapt here: the default (`predlast+enclast`:
# weights and the encoder's BatchNorm statistics) and `norm-only` (only the statistics follow the
# stream), so you can see which part of a gain comes from which.

# %%
import os

QUICK = os.environ.get("ADAJEPA_QUICK") == "1"
EPISODES = 2 if QUICK else 10   # per shift: fewer than evaluate's EvalConfig().episodes, to stay fast
SHIFT_LIST = ["blur"] if QUICK else ["blur", "snp5", "dark", "red_block"]
UNSEEN_TRAJECTORIES = 4 if QUICK else 20

import matplotlib.pyplot as plt
from IPython.display import Image, Markdown, display

from adajepa_mini import figures, notebook, reports
from adajepa_mini.adaptation import AdaptConfig, make_adapter_factory
from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.data import CollectConfig, collect
from adajepa_mini.envs import UNSEEN_SHAPES
from adajepa_mini.evaluation import EvalConfig, make_problems
from adajepa_mini.mpc import MPCConfig, collect_records
from adajepa_mini.shipped import ShippedBundle

notebook.setup()  # torch threads: $ADAJEPA_THREADS or 1, as the CLI sets them

MAX_STEPS = 3 if QUICK else MPCConfig().max_steps   # quick mode: 3, enough to run the loop
CEM = notebook.notebook_cem(QUICK)
mpc = MPCConfig(planner="cem", max_steps=MAX_STEPS, cem=CEM)
adapt_cfg = AdaptConfig()   # the library's default adaptation (preset predlast+enclast, train norm)
norm_cfg = AdaptConfig(preset="norm-only")   # no weight adapted: only the BatchNorm statistics follow
nm = notebook.notebook_model(QUICK)
model, _ = load_checkpoint(nm.checkpoint)
print("model:", nm.source)

# %%
figures.shift_gallery("T", [None, *SHIFT_LIST]);

# %% [markdown]
# ## Frozen vs adaptive under each visual shift (PushT model)
# Every shift uses the same start/goal pairs (seed 0); the env renders the goal image with the shift too.

# %%
runs = {}
for shift in SHIFT_LIST:
    problems = notebook.notebook_problems(nm, EPISODES, shift=shift)
    runs[shift] = {"frozen": collect_records(model, problems, mpc),
                   "adapted": collect_records(model, problems, mpc, make_adapter_factory(adapt_cfg)(model, len(problems))),
                   "norm-only": collect_records(model, problems, mpc, make_adapter_factory(norm_cfg)(model, len(problems)))}

# %%
rows = [{"shift": s, **r} for s, res in runs.items() for r in reports.summary_rows(res)]
display(Markdown(reports.markdown_table(rows)))

# %%
for shift, res in runs.items():
    figures.plot_cumulative(res, MAX_STEPS, f"PushT under {shift}: success vs MPC step")
    plt.show()

# %% [markdown]
# ## Unseen shapes
# The shape shift needs a model trained on several shapes: the shipped PushObj checkpoint (`python -m
# adajepa_mini recipe pushobj --ship`) was trained on T, L, Z and +; its goal file also holds held-out
# trajectories of the unseen shapes I, smallT and square. Here: frozen vs adaptive on the unseen `I`.
# (Without the PushObj checkpoint, e.g. in quick mode, the PushT model runs on freshly collected `I`
# trajectories: the setup only.)

# %%
figures.shape_gallery(UNSEEN_SHAPES);

# %%
if not QUICK and ShippedBundle("pushobj").exists():
    obj = notebook.notebook_model(QUICK, "pushobj")
    goals = obj.data
else:
    obj = nm
    goals = str(collect(CollectConfig(out=str(notebook.notebook_root() / "data" / "nb06-I"), shapes=("I",),
                                      trajectories=UNSEEN_TRAJECTORIES, test_fraction=0.5, overwrite=True),
                        progress=False))
obj_model, _ = load_checkpoint(obj.checkpoint)
problems = make_problems(EvalConfig(checkpoint=obj.checkpoint, data=goals, shape="I", episodes=EPISODES,
                                    seeds=(0,)), goals)
shape_runs = {"frozen": collect_records(obj_model, problems, mpc),
              "adapted": collect_records(obj_model, problems, mpc, make_adapter_factory(adapt_cfg)(obj_model, len(problems)))}
print("model:", obj.source)
display(Markdown(reports.markdown_table(reports.summary_rows(shape_runs))))
figures.plot_cumulative(shape_runs, MAX_STEPS, "Unseen shape I: success vs MPC step");

# %% [markdown]
# ## The full tables (3 seeds x 50 episodes)
# One `python -m adajepa_mini compare ...` run per row (frozen and adapted on the same episodes), collected
# by `python -m adajepa_mini tables adaptation ...` (the commands are listed under each table); shown here
# when they are in `results/`. The `target` column is the adaptation issue's target for that row.

# %%
for md in notebook.result_tables("norm/adaptation_*.md"):
    display(Markdown(f"**{md.stem}**\n\n" + md.read_text()))
    if md.with_suffix(".png").exists():
        display(Image(filename=str(md.with_suffix(".png"))))

# %%
assert set(runs) == set(SHIFT_LIST) and all(len(r["adapted"]) == EPISODES for r in runs.values())
