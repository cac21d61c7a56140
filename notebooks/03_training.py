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
# # 3. Training a JEPA world model
#
# **Time on a 2-core CPU:** full mode about 10 minutes (9.6 measured: collect 1,000 trajectories, train
# the default model 8 min, decoder 1 min, probes); quick mode (`ADAJEPA_QUICK=1`) about 20 seconds (24
# trajectories, the "tiny" preset, 1 epoch). This is the `quick` recipe done step by step.
#
# **The model.**
# - *Encoder*: a small ResNet maps a 64 px frame to an 8x8x48 map, then a projection head to a 96-D
#   visual latent; proprio (agent position and velocity) is embedded to 16-D. Observation latent = 112-D.
# - *Predictor*: a frame-causal transformer reads up to 3 tokens `[visual | proprio | action]` and
#   predicts the next observation latent at every position.
# - *Stop-gradient*: the targets (latents of the real next frames) are detached, so the encoder is
#   trained only through the predictions; a variance hinge keeps every latent dimension's std near 1,
#   otherwise encoder + predictor could collapse to a constant.
# - *Curvature*: `1 - cos` between successive latent steps (weight 0.1) straightens latent
#   trajectories, which makes planning by gradient descent and CEM easier.
# - *Auxiliary reconstruction* (this project's addition at CPU scale): a small decoder reconstructs each
#   window's first frame from its visual latent, with gradients into the encoder. Without it, the
#   prediction loss alone let the latent drop the block angle (a probe could not read it back, and a
#   post-hoc decoder drew the block as a round blob), and the success test needs the angle within 20 deg.

# %%
import os

QUICK = os.environ.get("ADAJEPA_QUICK") == "1"

import matplotlib.pyplot as plt
from IPython.display import Markdown, display

from adajepa_mini import figures, inspection, notebook, reports
from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.data import CollectConfig, collect, load_dataset
from adajepa_mini.decoder import load_decoder, train_decoder
from adajepa_mini.model import WorldModel, count_parameters, model_preset
from adajepa_mini.recipes import get_recipe
from adajepa_mini.train import TrainConfig, train

R = get_recipe("quick")   # full mode is this recipe; quick mode: tiny sizes whose results mean nothing
TRAJECTORIES = 24 if QUICK else R.trajectories
PRESET = "tiny" if QUICK else TrainConfig().preset
TRAIN = dict(epochs=1, log_every=2, val_windows=128) if QUICK else dict(steps=R.train_steps, minutes=R.train_minutes)
TRAIN["reconstruction_weight"] = R.reconstruction_weight  # the recipes' auxiliary reconstruction (see below)
DECODER = dict(epochs=1) if QUICK else dict(epochs=100, minutes=R.decoder_minutes)  # 100 epochs: as run_recipe

notebook.setup()  # torch threads: $ADAJEPA_THREADS or 1, as the CLI sets them

ROOT = notebook.notebook_root()
DATA, RUN = ROOT / "data" / "nb03", ROOT / "runs" / "nb03"

# %%
m = WorldModel(model_preset(PRESET))
display(Markdown(reports.markdown_table([{"part": n, "parameters": count_parameters(getattr(m, n))}
                                         for n in ("encoder", "proprio_encoder", "action_encoder", "predictor")])))

# %% [markdown]
# ## Data and live training
# The progress bar shows the loss and the throughput (windows per second). Every epoch validates on
# held-out trajectories against the *copy-last-latent* baseline (predicting "nothing moves").

# %%
collect(CollectConfig(out=str(DATA), shapes=R.shapes, trajectories=TRAJECTORIES, overwrite=True,
                      **({"test_fraction": 0.2} if QUICK else {})))  # quick: enough held-out trajectories
metrics = train(TrainConfig(data=str(DATA), out=str(RUN), preset=PRESET, overwrite=True, **TRAIN))

# %%
figures.plot_training(metrics);

# %%
if "probe_r2" in metrics:
    display(Markdown("Linear probes (R^2 on held-out frames, from the full latent):\n\n"
                     + reports.markdown_table([metrics["probe_r2"]["z"]])))

# %% [markdown]
# ## Latent spread: no collapse
# A collapsed encoder would give every frame the same latent (std near 0 in every dimension). The
# principal components coloured by the true block x show that the latent encodes the scene.

# %%
model, _ = load_checkpoint(RUN / "model.pt")
ds = load_dataset(DATA)
figures.plot_latent_spread(model, ds["test"], n=256 if QUICK else 1024);

# %% [markdown]
# ## Open-loop imagination, decoded
# The decoder is trained afterwards on *frozen* latents, only to make pictures. We encode one real frame,
# let the predictor imagine 5 model steps (25 env steps) with the recorded actions, and decode.

# %%
train_decoder(str(RUN / "model.pt"), data=str(DATA), overwrite=True, **DECODER)
decoder = load_decoder(RUN / "decoder.pt", model)
rollout = inspection.open_loop_rollout(model, decoder, ds["test"], traj=0, start=0, steps=5)
figures.plot_rollout(rollout);

# %%
assert metrics["epochs"][-1]["latent_std_mean"] > 0.05, "latents collapsed"
assert len(rollout["latent_mse"]) == 6
