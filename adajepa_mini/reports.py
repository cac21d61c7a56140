"""What a run writes for people to read: figures (PNG, atomically) and markdown tables.

Figures here are built on ``matplotlib.figure.Figure`` (no pyplot, so writing one never changes a
notebook's backend) and saved with :func:`adajepa_mini.storage.atomic_write_figure`. Frozen runs are
always ``FROZEN_COLOUR`` (tab:blue), adapted runs ``ADAPTED_COLOUR`` (tab:red) and the simulator oracle
``ORACLE_COLOUR`` (tab:gray), here, in the notebook figures (:mod:`adajepa_mini.figures`) and the viewer.
"""
from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np

from .storage import atomic_write_figure

FROZEN_COLOUR, ADAPTED_COLOUR, ORACLE_COLOUR = "tab:blue", "tab:red", "tab:gray"


def method_colour(name: str) -> str:
    """tab:blue for frozen, tab:gray for the oracle, tab:red for anything adapted."""
    n = name.lower()
    return FROZEN_COLOUR if "frozen" in n else ORACLE_COLOUR if "oracle" in n else ADAPTED_COLOUR


# ------------------------------------------------------------------------------------------ figures
def save_loss_plot(metrics: dict, path: Path) -> None:
    """Training loss (per log interval) and validation losses per epoch of a training run's metrics."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 3.6))
    ax = fig.subplots(1, 2)
    tr = metrics["train_log"]
    if tr:
        ax[0].plot([r["step"] for r in tr], [r["pred"] for r in tr], label="prediction MSE")
        ax[0].plot([r["step"] for r in tr], [r["loss"] for r in tr], label="total loss", alpha=0.7)
        ax[0].legend()
    else:  # a run shorter than one log interval
        ax[0].text(0.5, 0.5, "no training log yet", ha="center", va="center", transform=ax[0].transAxes)
    ax[0].set(title="Training", xlabel="step", ylabel="loss", yscale="log")
    ep = metrics["epochs"]
    steps = [r["step"] for r in ep]
    for key, label in (("val_pred", "teacher-forced"), ("val_copy_last", "copy last latent"),
                       ("val_rollout5", "5-step open loop")):
        ax[1].plot(steps, [r[key] for r in ep], marker="o", label=label)
    ax[1].set(title="Validation (held-out trajectories)", xlabel="step", ylabel="latent MSE", yscale="log")
    ax[1].legend()
    atomic_write_figure(fig, path)


def save_cumulative_plot(curves: dict[str, np.ndarray], path: Path, title: str) -> None:
    """Cumulative success vs MPC step of an evaluation, one line per method (frozen blue, adapted red)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.5, 3.8))
    ax = fig.subplots()
    for name, c in curves.items():
        ax.plot(np.arange(1, len(c) + 1), 100 * c, marker=".", label=name, color=method_colour(name))
    ax.set(xlabel="MPC step (5 env steps each)", ylabel="cumulative success (%)", title=title, ylim=(0, 100))
    ax.grid(alpha=0.3)
    ax.legend()
    atomic_write_figure(fig, path)


def save_comparison_plot(results: dict[str, dict], pred_error_curves: dict[str, list[float | None]],
                         max_steps: int, path: Path, title: str) -> None:
    """A comparison's cumulative success and latent prediction error per MPC step, one line per method."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(11, 3.8))
    ax = fig.subplots(1, 2)
    steps = np.arange(1, max_steps + 1)
    palette = itertools.cycle(["tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
                               "tab:cyan", "tab:green", "tab:gray"])
    for name, r in results.items():
        colour = FROZEN_COLOUR if name == "frozen" else (ADAPTED_COLOUR if len(results) == 2 else next(palette))
        ax[0].plot(steps, 100 * np.array(r["cumulative_success"]), marker=".", color=colour, label=name)
        curve = [np.nan if v is None else v for v in pred_error_curves[name]]
        ax[1].plot(steps, curve, marker=".", color=colour, label=name)
    ax[0].set(xlabel="MPC step", ylabel="cumulative success (%)", title=title, ylim=(0, 100))
    ax[1].set(xlabel="MPC step", ylabel="latent MSE of executed chunk", title="Prediction error while acting")
    for a in ax:
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
        a.grid(alpha=0.3)
        a.legend()
    atomic_write_figure(fig, path)


# ------------------------------------------------------------------------------------------- tables
def markdown_table(rows: list[dict]) -> str:
    """A list of dicts with the same keys as a markdown table."""
    if not rows:
        return "(no rows)"
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r.get(k, "")) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def comparison_table(results: dict[str, dict], pairs: dict[str, dict], command: str) -> str:
    """A comparison as markdown: success with CI, per seed, delta and paired counts vs frozen, adapt ms."""
    f = results["frozen"]
    lines = ["| method | success % (95% CI) | per seed | delta vs frozen | only this / only frozen (McNemar p) | adapt ms |",
             "|---|---|---|---|---|---|"]
    for name, r in results.items():
        lo, hi = r["success_ci95"]
        seeds = ", ".join(f"{100 * v:.0f}" for v in r["per_seed"].values())
        delta = "" if name == "frozen" else f"{100 * (r['success_rate'] - f['success_rate']):+.1f}"
        pr = pairs.get(name)
        pair = "" if pr is None else f"{pr['only_adapted']} / {pr['only_frozen']} (p={pr['mcnemar_p']:.2f})"
        ams = r.get("adapt_ms_median")
        lines.append(f"| {name} | {100 * r['success_rate']:.1f} ({100 * lo:.0f}-{100 * hi:.0f}) | {seeds} | {delta} | "
                     f"{pair} | {'' if ams is None else f'{ams:.1f}'} |")
    return "\n".join(lines) + f"\n\nCommand: `{command}`\n"


def summary_rows(results: dict[str, list[Any]]) -> list[dict]:
    """One row per method of episode records: success, median final position error, mean MPC steps and
    mean planning/adaptation time per step."""
    rows = []
    for name, recs in results.items():
        dist = [r.distances()["final_pos_err"] for r in recs]
        steps = [s for r in recs for s in r.steps]
        adapt = [s.adapt["adapt_ms"] for s in steps if s.adapt]
        rows.append({"method": name, "episodes": len(recs),
                     "success %": round(100 * float(np.mean([r.success for r in recs])), 1),
                     "median final pos err (px)": round(float(np.median(dist)), 1),
                     "mean MPC steps": round(float(np.mean([r.mpc_steps for r in recs])), 2),
                     "plan ms/step": round(float(np.mean([s.plan_ms for s in steps])), 1),
                     "adapt ms/step": round(float(np.mean(adapt)), 1) if adapt else 0.0})
    return rows
