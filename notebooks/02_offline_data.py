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
# # 2. Offline data: reward-free trajectories, contacts, windows
#
# **Time on a 2-core CPU:** full mode under 1 minute (200 trajectories; 6 s measured); quick mode (`ADAJEPA_QUICK=1`)
# a few seconds (20 trajectories). Data goes under `runs/notebooks/` (or `$ADAJEPA_NB_ROOT`), never into
# tracked files.
#
# A JEPA world model learns from logged interaction without rewards or goals. The exploration policy
# alternates *pushes* toward a random point on the block (70%) with smooth random walks, so most
# trajectories touch the block.

# %%
import json
import os

QUICK = os.environ.get("ADAJEPA_QUICK") == "1"

from IPython.display import Markdown, display

from adajepa_mini import figures, notebook
from adajepa_mini.data import CollectConfig, WindowDataset, collect, load_dataset, sample_goals

TRAJECTORIES = 20 if QUICK else CollectConfig().trajectories   # quick mode: a tenth of the default

notebook.setup()  # torch threads: $ADAJEPA_THREADS or 1, as the CLI sets them

ROOT = notebook.notebook_root()

# %% [markdown]
# ## Collect
# `collect` writes one directory atomically: per split (`train`, `test`) the 7-D states, the actions, the
# 64 px frames and the contact counts, plus `meta.json` (config, normalisation statistics, summary).
# The same command on the CLI: `python -m adajepa_mini collect --shapes T --trajectories 200 --out DIR`.

# %%
path = collect(CollectConfig(out=str(ROOT / "data" / "nb02"), shapes=("T",), trajectories=TRAJECTORIES,
                             test_fraction=0.2, overwrite=True))   # 2x the default held-out share: more goals below
ds = load_dataset(path)
print(json.dumps(ds.meta["summary"], indent=1))

# %%
print({k: v.shape for k, v in vars(ds["train"]).items() if hasattr(v, "shape")})

# %% [markdown]
# ## Contact statistics
# Without contact the data would teach nothing about pushing. Left: how often the pusher touches the
# block; middle/right: how far the block moves and turns over 25 env steps (the goal distance used in
# evaluation); right: the action distribution.

# %%
figures.plot_dataset_stats(ds);

# %%
figures.plot_trajectory(ds["train"], 0, every=10);

# %% [markdown]
# ## Windows, frameskip and history
# The model does not see single env steps. One *model step* is 5 env steps (frameskip 5, 0.5 s), and its
# action is the 5 env actions concatenated (10-D). A training window holds 3 history frames and the
# target frame; the predictor, which sees at most 3 frames, predicts the next latent at every position.

# %%
windows = WindowDataset(ds["train"])
item = windows[0]
print(f"{len(windows)} windows; one window:", {k: tuple(v.shape) for k, v in item.items()})
figures.plot_window(windows, 0);

# %% [markdown]
# ## Goals for evaluation
# An evaluation problem is a held-out trajectory segment: start at state t, reach the recorded state
# (and image) 25 env steps later. `sample_goals` is reproducible from its seed, so every method faces
# the same problems.

# %%
goals = sample_goals(ds["test"], 4, seed=0)
assert len(goals) == 4 and goals[0].goal_pixels.shape == (64, 64, 3)
figures.plot_goals(goals);
