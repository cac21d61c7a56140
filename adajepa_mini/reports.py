"""What a run writes for people to read: figures (PNG, atomically) and markdown tables.

Figures here are built on ``matplotlib.figure.Figure`` (no pyplot, so writing one never changes a
notebook's backend) and saved with :func:`adajepa_mini.storage.atomic_write_figure`. Frozen runs are
always ``FROZEN_COLOUR`` (tab:blue), adapted runs ``ADAPTED_COLOUR`` (tab:red) and the simulator oracle
``ORACLE_COLOUR`` (tab:gray), here, in the notebook figures (:mod:`adajepa_mini.figures`) and the viewer
(an adaptation diagnostic compares several adapted configs: each gets a colour of its own).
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


def save_diagnostic_plot(result: dict[str, Any], path: Path) -> None:
    """An adaptation diagnostic's error vs adapted chunks (one-step, rollout; solid frozen space, dotted own)
    and parameter drift, frozen blue."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 3.4))
    axes = fig.subplots(1, 3)
    colours = ("tab:red", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan",
               "tab:gray", "black")
    ks = np.arange(result["chunks"] + 1)
    for i, (name, r) in enumerate(result["methods"].items()):
        c = FROZEN_COLOUR if name == "frozen" else colours[(i - 1) % len(colours)]
        for ax, metric in zip(axes, ("one_step", "rollout")):
            ax.plot(ks, r[metric]["frozen"], color=c, marker=".", label=name)
            if name != "frozen":
                ax.plot(ks, r[metric]["own"], color=c, ls=":")
        if "param_change_rel" in r:
            axes[2].plot(ks[1:], r["param_change_rel"], color=c, marker=".", label=name)
    for ax, title in zip(axes, ("next chunk, one-step", f"next {result['horizon']} chunks, open-loop rollout",
                                "parameter drift")):
        ax.set(title=title, xlabel="adapted chunks k")
    axes[0].set(ylabel="latent MSE (solid: frozen space, dotted: own)", yscale="log")
    axes[1].set(yscale="log")
    axes[2].set(ylabel="||w - w0|| / ||w0||")
    axes[0].legend(fontsize=6)
    fig.suptitle(result["setting"], fontsize=9)
    atomic_write_figure(fig, path, dpi=72)


# ------------------------------------------------------------------------------------------- tables
def diagnostic_table(result: dict[str, Any]) -> str:
    """Markdown of an adaptation diagnostic (:mod:`adajepa_mini.diagnostic`): the summary table (ratios to frozen
    over k = 1 .. K, and at K) and the per-k frozen-space errors."""
    K, summ = result["chunks"], result["summary"]
    cols = [("one_step_frozen", "1-step frozen"), ("one_step_frozen_last", "1-step at K"),
            ("rollout_frozen", f"{result['horizon']}-step frozen"), ("rollout_frozen_last", f"{result['horizon']}-step at K"),
            ("one_step_own", "1-step own"), ("rollout_own", f"{result['horizon']}-step own"),
            ("one_step_normalised", "1-step normalised"), ("rollout_normalised", f"{result['horizon']}-step normalised")]
    lines = [f"Setting: {result['setting']}. Command: `{result.get('command', '')}`", "",
             f"Next-chunk latent error after k adapted chunks, mean over k = 1..{K} (and at k = K), as a ratio to "
             "frozen (< 1: better; the frozen row gives its values). Spaces: frozen = the frozen encoder's latents of "
             "the same frames, own = the adapted model's, normalised = own visual error / its latents' "
             "motion (the error of predicting that nothing moves); motion: the adapted latents' motion over the next "
             "chunk relative to frozen's; better: share of (trajectory, k) whose rollout error (frozen space) is below "
             "frozen's.", "",
             "| config | " + " | ".join(c for _, c in cols) + " | buffer loss before -> after | drift at K (rel.) "
             "| motion at K | better |", "|" + "---|" * (len(cols) + 5)]
    for name, r in summ.items():
        if name == "frozen":
            vals = ["" if key.endswith("_last") else f"{r[key]:.4f}" for key, _ in cols]
            lines.append("| frozen | " + " | ".join(vals) + " | | | | |")
            continue
        vals = [f"{r[key + '_ratio'] if not key.endswith('_last') else r[key[:-5] + '_last_ratio']:.3f}" for key, _ in cols]
        lines.append(f"| {name} | " + " | ".join(vals) + f" | {r['loss_before']:.4f} -> {r['loss_after']:.4f} "
                     f"| {r['param_change_rel']:.4f} | {r['motion']:.3f} | {r['better']:.2f} |")
    for metric, label in (("one_step", "one-step"), ("rollout", f"{result['horizon']}-step rollout")):
        ks = sorted({0, 1, 2, 3, 5, K} & set(range(K + 1)))
        lines += ["", f"{label} error (frozen space) after k chunks:", "",
                  "| config | " + " | ".join(f"k={k}" for k in ks) + " |", "|" + "---|" * (len(ks) + 1)]
        for name, r in result["methods"].items():
            lines.append(f"| {name} | " + " | ".join(f"{r[metric]['frozen'][k]:.4f}" for k in ks) + " |")
    return "\n".join(lines) + "\n"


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
