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
# # 1. The environments: PushT / PushObj
#
# **Time on a 2-core CPU:** full mode < 1 minute; quick mode (`ADAJEPA_QUICK=1`) a few seconds.
#
# A round pusher (blue disc) pushes a rigid block on a 512 x 512 px table. The goal is a *pose* of the
# block (green outline) and of the pusher. PushT is PushObj with the T-shaped block; PushObj trains on
# the shapes T, L, Z, + and tests on unseen shapes I, smallT, square.

# %%
import os

QUICK = os.environ.get("ADAJEPA_QUICK") == "1"
DEMO_STEPS = 15 if QUICK else 60   # env steps of the push demo

import ipywidgets as widgets
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

from adajepa_mini import figures, inspection, notebook, reports
from adajepa_mini.envs import SHAPES, SHIFTS

notebook.setup()  # torch threads: $ADAJEPA_THREADS or 1, as the CLI sets them

# %% [markdown]
# ## Every shape
# Each block is a union of boxes with a true centre of gravity and moment of inertia (`inertia="lineage"`
# gives the PushT lineage's instead). The state of the world is 7 numbers: agent x, y, block x, y, block
# angle, agent vx, vy.

# %%
figures.shape_gallery();

# %% [markdown]
# ## Every visual shift
# At test time the *observation* can be corrupted while the physics stays the same: Gaussian blur,
# salt-and-pepper noise (1% / 5%), darkening, or a colour change of the block, goal anchor or agent.
# The model only ever sees 64 x 64 px frames like these.

# %%
figures.shift_gallery("T");

# %% [markdown]
# ## The physics
# The agent is a kinematic disc driven by a PD controller toward `position + 100 * action` (an action of
# 0.15 means "aim 15 px further"); 100 Hz physics, 10 Hz control, quasi-static block (no sliding after
# contact ends), frictionless pusher-block contact by default (`contact_friction`, as in the PushT lineage;
# the shipped models' data used 1, and their episodes still run with it). `info["contacts"]` counts the
# physics substeps (of 10) with pusher-block contact.

# %%
demo = inspection.push_demo("T", action=(0.15, 0.0), steps=DEMO_STEPS)
figures.plot_push_demo(demo);

# %%
moved = np.linalg.norm(demo["states"][-1, 2:4] - demo["states"][0, 2:4])
print(f"block moved {moved:.0f} px; steps with contact: {(demo['contacts'] > 0).sum()} of {len(demo['contacts'])}")

# %% [markdown]
# ## What success means
# The official PushT criterion: the joint position error of agent and block (4 numbers) below 20 px and
# the wrapped block-angle error below pi/9 (20 degrees). Note that the *agent* has to be in place too.

# %%
cases = inspection.success_examples()
display(Markdown(reports.markdown_table([{k: v for k, v in c.items() if k != "state"} for c in cases])))
figures.plot_success_examples(cases);

# %% [markdown]
# ## Try it: pick a shape and a shift
# (Headless runs call the callback directly below and check what it returns.)

# %%
shown = {}
out = widgets.Output()

def show(shape, shift):
    img = inspection.observation(shape, None if shift == "clean" else shift)
    shown.update(shape=shape, shift=shift, image=img)
    with out:
        out.clear_output(wait=True)
        fig, ax = plt.subplots(figsize=(3, 3))
        ax.imshow(img); ax.set_title(f"{shape}, {shift}"); ax.axis("off")
        plt.show()
    return img

shape_w = widgets.Dropdown(options=list(SHAPES), value="T", description="shape")
shift_w = widgets.Dropdown(options=["clean", *SHIFTS], value="clean", description="shift")
for w in (shape_w, shift_w):
    w.observe(lambda _: show(shape_w.value, shift_w.value), names="value")
display(widgets.VBox([widgets.HBox([shape_w, shift_w]), out]))

# %%
img = show("Z", "snp5")
assert shown["shape"] == "Z" and img.shape == (64, 64, 3) and img.dtype == np.uint8
