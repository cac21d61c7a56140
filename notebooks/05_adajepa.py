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
# # 5. AdaJEPA: plan, execute, adapt, replan
#
# **Time on a 2-core CPU:** full mode about 2 minutes with the shipped checkpoint (one adapted episode
# step by step, then 10 problems frozen and adapted with CEM, up to 20 MPC steps); add about 10 minutes the
# first time if the checkpoint is missing (the `quick` recipe is trained). Quick mode (`ADAJEPA_QUICK=1`):
# about 20 seconds (tiny model, tiny CEM; the numbers mean nothing).
#
# After every executed chunk the new real transition joins a small buffer (the last 5 chunks by default),
# and a few selected weights take one gradient step on the *training* loss (stop-gradient latent
# prediction) on that buffer. No reward, no goal: the model just corrects its own prediction errors in
# the conditions it meets. Each episode gets its own copy of the adapted weights; the base model is
# never written.
#
# The encoder's BatchNorm statistics adapt too (`norm_mode`, as the reference code: its update runs the
# encoder in train mode). Each episode keeps its own running mean and variance of every BatchNorm layer;
# after each chunk they become those of the buffer's frames (and, before the first plan, of the first
# frame and the goal). A darkened frame then looks normal to the encoder again: on its own (preset
# `norm-only`, no weight changed) this recovers most of what the dark shift costs.
#
# Adaptation only makes sense when the model is *wrong*: on in-distribution goals an update mostly adds
# noise. The library's default is the paper's loop (an update after every executed chunk); a *surprise
# gate* is an option (`AdaptConfig(gate=0.05)`): the weights then move only when the prediction loss on
# the buffer exceeds it (the loss is about 0.005 on clean PushT transitions, 0.2 when the image is
# darkened). This notebook runs its episodes under the `dark` shift (half brightness), where the model is
# wrong.

# %%
import os
from dataclasses import replace

QUICK = os.environ.get("ADAJEPA_QUICK") == "1"
EPISODES = 2 if QUICK else 10   # fewer than evaluate's EvalConfig().episodes, to stay fast

import ipywidgets as widgets
import matplotlib.pyplot as plt
from IPython.display import Markdown, display

from adajepa_mini import figures, inspection, notebook, reports
from adajepa_mini.adaptation import AdaptConfig, make_adapter_factory, select_parameters
from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.mpc import MPCConfig, collect_records

notebook.setup()  # torch threads: $ADAJEPA_THREADS or 1, as the CLI sets them

MAX_STEPS = 3 if QUICK else MPCConfig().max_steps   # quick mode: 3, enough to run the loop
CEM = notebook.notebook_cem(QUICK)
mpc = MPCConfig(planner="cem", max_steps=MAX_STEPS, cem=CEM)
nm = notebook.notebook_model(QUICK)
model, _ = load_checkpoint(nm.checkpoint)
SHIFT = "dark"
problems = notebook.notebook_problems(nm, EPISODES, shift=SHIFT)
clean_problems = notebook.notebook_problems(nm, 1)
print("model:", nm.source)

# %% [markdown]
# ## Which weights adapt
# The library's defaults (`AdaptConfig()`): the preset `predlast+enclast` adapts the last predictor block,
# the predictor's final norm and the encoder's projection head, with a fresh Adam every MPC step, on the
# buffer of recent transitions, after every MPC step as in the paper (`gate` 0).

# %%
adapt_cfg = AdaptConfig()
knobs = adapt_cfg.to_dict()
print({k: knobs[k] for k in ("preset", "pred_lr", "enc_lr", "optimizer", "steps", "buffer", "gate", "gate_on",
                              "norm_mode", "norm_momentum", "norm_init")})
print("\n".join(select_parameters(model, adapt_cfg)))

# %% [markdown]
# ## The surprise gate (an option) on a clean episode
# The same loop on an undistorted goal, with the gate option at 0.05: the model predicts well, so (almost)
# no step passes the gate and the episode plans as the frozen model would. Without it (the default) every
# step updates, which on clean goals costs success (see the README's table).

# %%
gated_cfg = replace(adapt_cfg, gate=0.05)
clean_trace = inspection.trace_episode(model, clean_problems, mpc, make_adapter_factory(gated_cfg)(model, 1))
clean_steps = clean_trace["records"][0].steps
print(f"clean episode: {sum(s.adapt['updated'] for s in clean_steps)} of {len(clean_steps)} MPC steps updated the "
      f"weights; newest-transition loss median {sorted(s.adapt['new_loss_before'] for s in clean_steps)[len(clean_steps) // 2]:.4f}")

# %% [markdown]
# ## One episode under the dark shift, step by step
# `loss before` / `loss after`: the prediction loss on the buffer before and after that MPC step's
# update; `pred error`: how well the model (before the update) predicted the chunk it just executed.

# %%
adapter = make_adapter_factory(adapt_cfg)(model, 1)
trace = inspection.trace_episode(model, problems[:1], mpc, adapter)
record = trace["records"][0]
display(Markdown(reports.markdown_table(inspection.adapt_rows(record))))

# %%
figures.plot_adapt_steps(record);

# %%
changes = inspection.weight_changes(adapter, episode=0)
figures.plot_weight_changes(changes, "Which weights moved in this episode (L2 change from frozen)");

# %% [markdown]
# ## Frozen vs adaptive on the same goals
# Same problems, same planner noise (one RNG per episode); the only difference is the adapter.

# %%
results = {"frozen": collect_records(model, problems, mpc),
           "adapted": collect_records(model, problems, mpc, make_adapter_factory(adapt_cfg)(model, len(problems)))}
display(Markdown(reports.markdown_table(reports.summary_rows(results))))
figures.plot_cumulative(results, MAX_STEPS, f"Frozen vs adapted ({adapt_cfg.preset}), CEM, {SHIFT} shift");

# %% [markdown]
# Toggle between the two runs to see each one's executed paths on the first problem.

# %%
view = {}
out = widgets.Output()

def show_method(name):
    view.update(method=name, rows=reports.summary_rows({name: results[name]}))
    with out:
        out.clear_output(wait=True)
        figures.plot_paths({name: results[name][0]})
        plt.show()
    return view["rows"]

toggle = widgets.ToggleButtons(options=list(results), description="run")
toggle.observe(lambda ch: show_method(ch["new"]), names="value")
display(widgets.VBox([toggle, out]))

# %%
rows = show_method("adapted")
assert view["method"] == "adapted" and rows[0]["episodes"] == EPISODES
assert all(s.adapt is not None for s in record.steps) and max(c["change"] for c in changes.values()) > 0
