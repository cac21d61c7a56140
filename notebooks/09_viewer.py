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
# # 9. The live viewer: frozen and adaptive side by side
#
# **Time on a 2-core CPU:** full mode under 1 minute for the scripted side-by-side episode (standard
# CEM, up to 20 MPC steps, twice: frozen and adaptive), then as long as you like to play in the browser.
# Quick mode (`ADAJEPA_QUICK=1`): about 10 seconds (tiny model, tiny CEM, 3 MPC steps).
#
# The viewer is a small viser web server running in this kernel's background threads. It streams every
# MPC step: the 3D board (frozen agent blue, adaptive agent red, goal green), the executed and planned
# paths, what the model sees, the goal image, the decoder's picture of the imagined next frames, and the
# latent prediction error of each executed chunk. Open the printed URL (or the IFrame below) and press
# **Run**; the same controls exist for shape, shift, planner, adaptation preset, learning rate and buffer.

# %%
import os

QUICK = os.environ.get("ADAJEPA_QUICK") == "1"

from IPython.display import IFrame, display

import viewer
from adajepa_mini import notebook
from viewer.spec import RunSpec

notebook.setup()  # torch threads: $ADAJEPA_THREADS or 1, as the CLI sets them
MAX_STEPS = 3 if QUICK else RunSpec().max_steps   # the viewer's default: MPCConfig().max_steps

# %% [markdown]
# ## Start the server
# The viewer binds 127.0.0.1 (only this machine can connect); a busy port moves to the next free one.

# %%
nb = notebook.notebook_model(QUICK)
app = viewer.launch(checkpoint=nb.checkpoint, data=nb.data, port=8080, verbose=False)
print(nb.source, "->", app.url)
display(IFrame(app.url, width=1100, height=700))

# %% [markdown]
# ## A scripted side-by-side episode
# The same start and goal, once frozen and once adapting `predlast+enclast` under a dark shift. The
# browser (if open) watches it live; here we read the streamed record afterwards.

# %%
spec = RunSpec(shift="dark", mode="side by side", max_steps=MAX_STEPS, seed=100,  # seed 100: a tuning seed
               cem=notebook.notebook_cem(QUICK))  # shape, index, adaptation: RunSpec's (the library's) defaults
stream = app.run_blocking(spec, timeout=1800)
print(stream.status())

# %%
import matplotlib.pyplot as plt
from adajepa_mini.reports import ADAPTED_COLOUR, FROZEN_COLOUR

x, *ys = stream.error_series()
assert len(ys) == 2 and len(x) >= 1          # both agents streamed at least one MPC step
fig, ax = plt.subplots(figsize=(6, 3.5))
for name, y, c in zip(stream.agents, ys, (FROZEN_COLOUR, ADAPTED_COLOUR)):
    ax.plot(x, y, marker="o", color=c, label=name)
ax.set(xlabel="MPC step", ylabel="latent MSE of executed chunk", title="What the viewer plotted (dark shift)")
ax.legend(); ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# Stop the server when you are done (closing the browser tab does not stop it).

# %%
app.stop()
