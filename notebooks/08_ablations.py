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
# # 8. Ablations, interactively
#
# **Time on a 2-core CPU:** full mode about 2-4 minutes per setting you run (10 problems, up to 20 CEM
# MPC steps, shipped PushT checkpoint; the cells below run the frozen baseline and 2 settings, about
# 3.5 minutes measured; the experiment-grid cell at the end adds about 3, not measured); add about 10
# minutes the first time if no checkpoint is shipped. Quick mode (`ADAJEPA_QUICK=1`): about 20 seconds.
#
# Pick which layers adapt (every preset, LoRA included), scale the learning rates, set the number of
# gradient steps per MPC step, the buffer and the surprise gate (0 = update on every step, as in the paper),
# press **Run**: the setting is evaluated on the same problems as the frozen baseline and added to the plot.
# The problems use the `dark` shift, where the frozen model is wrong and adaptation has something to fix.

# %%
import os

QUICK = os.environ.get("ADAJEPA_QUICK") == "1"
EPISODES = 2 if QUICK else 10   # fewer than evaluate's EvalConfig().episodes, to stay fast

import ipywidgets as widgets
import matplotlib.pyplot as plt
from IPython.display import Markdown, display

from adajepa_mini import figures, notebook, reports
from adajepa_mini.adaptation import PRESETS, AdaptConfig, make_adapter_factory
from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.mpc import MPCConfig, collect_records

notebook.setup()  # torch threads: $ADAJEPA_THREADS or 1, as the CLI sets them

MAX_STEPS = 3 if QUICK else MPCConfig().max_steps   # quick mode: 3, enough to run the loop
CEM = notebook.notebook_cem(QUICK)
mpc = MPCConfig(planner="cem", max_steps=MAX_STEPS, cem=CEM)
nm = notebook.notebook_model(QUICK)
model, _ = load_checkpoint(nm.checkpoint)
problems = notebook.notebook_problems(nm, EPISODES, shift="dark")
results = {"frozen": collect_records(model, problems, mpc)}
print("model:", nm.source)

# %%
out = widgets.Output()
D = AdaptConfig()               # the library's defaults: every control starts there
D_BUFFER = D.to_dict()["buffer"]  # e.g. "recent5"

def run_setting(preset=D.preset, lr_scale=D.lr_scale, steps=D.steps, buffer=D_BUFFER, gate=D.gate):
    """Evaluate one adaptation setting on the shared problems; store and return its summary row."""
    cfg = AdaptConfig(preset=preset, lr_scale=lr_scale, steps=steps, buffer=buffer, gate=gate)
    name = f"{preset} lr x{lr_scale:g} U={steps} {buffer} gate {gate:g}"
    results[name] = collect_records(model, problems, mpc, make_adapter_factory(cfg)(model, len(problems)))
    rows = reports.summary_rows(results)
    with out:
        out.clear_output(wait=True)
        display(Markdown(reports.markdown_table(rows)))
        figures.plot_ablation({r["method"]: r for r in rows})
        plt.show()
    return rows[-1]

preset_w = widgets.Dropdown(options=[p for p in PRESETS if p not in ("frozen", "custom")], value=D.preset,
                            description="adapt")
lr_w = widgets.FloatLogSlider(value=D.lr_scale, base=10, min=-1, max=1, step=0.25, description="lr scale")
steps_w = widgets.IntSlider(value=D.steps, min=1, max=5, description="grad steps")
buffer_w = widgets.Dropdown(options=list(dict.fromkeys([D_BUFFER, "recent1", "recent10", "hard3", "none"])),
                            value=D_BUFFER, description="buffer")
gate_w = widgets.FloatSlider(value=D.gate, min=0.0, max=0.2, step=0.01, description="gate")
button = widgets.Button(description="Run", button_style="primary")
button.on_click(lambda _: run_setting(preset_w.value, lr_w.value, steps_w.value, buffer_w.value, gate_w.value))
display(widgets.VBox([widgets.HBox([preset_w, lr_w, gate_w]), widgets.HBox([steps_w, buffer_w, button]), out]))

# %% [markdown]
# Headless (and as a starting point): two settings run by calling the callback directly.

# %%
row_default = run_setting()   # the library's default setting
row_lora = run_setting("lora", 1.0 if QUICK else 3.0, 2 if QUICK else 1)   # LoRA: this notebook's pick
assert len(results) == 3 and row_lora["method"].startswith("lora") and row_lora["episodes"] == EPISODES

# %%
summary = {r["method"]: r for r in reports.summary_rows(results)}
figures.plot_ablation(summary);

# %%
figures.plot_cumulative(results, MAX_STEPS, "Ablation settings: success vs MPC step");

# %% [markdown]
# ## The precomputed grid
# `python -m adajepa_mini compare ... --presets ... --grid lr_scale=...` evaluates every preset x knob
# value on the same problems; its markdown tables (with the exact command) and plots are in `results/`.

# %%
for md in notebook.result_tables("ablation*.md") + notebook.result_tables("tune_*.md"):
    display(Markdown(f"**{md.stem}**\n\n" + md.read_text()))
print(len(notebook.result_tables("ablation*.md")) + len(notebook.result_tables("tune_*.md")), "precomputed ablation tables")

# %% [markdown]
# ## The paper's experiments as grids
# `python -m adajepa_mini experiment NAME` runs a whole grid (settings x planners x methods x seeds) on the
# sweep runner and writes `results/NAME/` (table, curves). Below: the table of any experiment run so far,
# and any single cell of a grid re-run here from the widgets (in quick mode at the `--quick` size).

# %%
from adajepa_mini import experiments
from adajepa_mini.sweep import run_cell

from IPython.display import Image

for name in [*experiments.EXPERIMENTS, "data-scale"]:
    table = notebook.result_tables(f"{name}/table.md")
    if not table:
        print(f"{name}: not run yet (python -m adajepa_mini experiment {name})")
        continue
    display(Markdown(table[0].read_text()))
    for png in notebook.result_tables(f"{name}/*.png"):   # curves.png, heatmaps.png, data_scale.png
        display(Image(filename=str(png), width=900))

grid = {name: experiments.grid(exp, quick=QUICK) for name, exp in experiments.EXPERIMENTS.items()}
exp_w = widgets.Dropdown(options=list(grid), value="dynamics-shift", description="experiment")
cell_w = widgets.Dropdown(description="cell")
exp_w.observe(lambda ch: setattr(cell_w, "options", [c.id for _, c in grid[ch["new"]]]), names="value")
cell_w.options = [c.id for _, c in grid[exp_w.value]]
cell_out = widgets.Output()

def run_grid_cell(experiment, cell_id):
    """Run one cell of an experiment's grid in this kernel; returns its evaluate result."""
    cell = next(c for _, c in grid[experiment] if c.id == cell_id)
    result = run_cell(cell)
    with cell_out:
        cell_out.clear_output(wait=True)
        print(f"{cell_id}: {result['success_rate']:.0%} of {result['n_episodes']} episodes solved")
    return result

run_w = widgets.Button(description="Run cell", button_style="primary")
run_w.on_click(lambda _: run_grid_cell(exp_w.value, cell_w.value))
display(widgets.VBox([widgets.HBox([exp_w, cell_w, run_w]), cell_out]))

# %%
one = run_grid_cell("dynamics-shift", "damping_50-gd-predlast+enclast-s0")   # headless: one cell
assert one["n_episodes"] == (experiments.QUICK["episodes"] if QUICK else experiments.EPISODES)
