"""The experiment grids' figures, drawn from their table rows (:mod:`adajepa_mini.experiments`): cumulative
success curves, lr x U gain heatmaps, latency bars and the data-scale lines and heatmaps."""
from __future__ import annotations

import io
import math
import re
from pathlib import Path

import numpy as np

from .reports import method_colour
from .storage import atomic_write_bytes, atomic_write_figure


def plot(rows: list[dict], path: Path) -> None:
    """Cumulative success per (setting, planner): one panel each, a line per method."""
    from matplotlib.figure import Figure

    panels = list(dict.fromkeys((r["setting"], r["planner"]) for r in rows))
    cols = min(4, len(panels))
    nrows = math.ceil(len(panels) / cols)
    fig = Figure(figsize=(3.2 * cols, 2.6 * nrows))
    axes = fig.subplots(nrows, cols, squeeze=False, sharey=True)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    styles = ("-", "--", ":", "-.")
    for ax, (setting, planner) in zip(axes.flat, panels):
        for r in rows:
            if (r["setting"], r["planner"]) == (setting, planner):
                curve, i = 100 * np.array(r["cumulative"]), methods.index(r["method"])
                ax.plot(np.arange(1, len(curve) + 1), curve, label=r["method"], color=method_colour(r["method"]),
                        linestyle=styles[i % len(styles)], alpha=1.0 if i < 4 else 0.5)
        ax.set(title=f"{setting}, {planner.upper()}", xlabel="MPC step", ylim=(0, 100))
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    axes[0, 0].set_ylabel("cumulative success %")
    axes[0, 0].legend(fontsize=7)
    atomic_write_figure(fig, path)


def gain_grids(rows: list[dict]) -> tuple[list[float], list[int], dict[tuple[str, str], np.ndarray]]:
    """(lr scales, gradient steps, {(setting, buffer): success gain over frozen in points, steps x lr scales})
    from the rows of methods named ``lr<scale>-U<steps>-<buffer>`` (at 20 steps, or the run's length)."""
    named = [(r, re.fullmatch(r"lr([0-9.]+)-U(\d+)-(\w+)", r["method"])) for r in rows]
    named = [(r, m) for r, m in named if m]
    lrs = sorted({float(m[1]) for _, m in named})
    us = sorted({int(m[2]) for _, m in named})
    key = next((k for k in rows[0] if k.startswith("at")), "at20") if rows else "at20"
    frozen = {(r["setting"], r["planner"]): r[key]["success"] for r in rows if "paired" not in r}
    grids: dict[tuple[str, str], np.ndarray] = {}
    for r, m in named:
        g = grids.setdefault((r["setting"], m[3]), np.full((len(us), len(lrs)), np.nan))
        gain = r[key]["success"] - frozen[(r["setting"], r["planner"])]
        g[us.index(int(m[2])), lrs.index(float(m[1]))] = 100 * gain
    return lrs, us, grids


def heatmaps(rows: list[dict], path: Path) -> dict[tuple[str, str], np.ndarray]:
    """Plot :func:`gain_grids` as one heatmap per setting (rows) and buffer (columns); returns the grids."""
    from matplotlib.figure import Figure

    lrs, us, grids = gain_grids(rows)
    if not grids:
        return grids
    settings = list(dict.fromkeys(s for s, _ in grids))
    buffers = list(dict.fromkeys(b for _, b in grids))
    fig = Figure(figsize=(2.6 * len(buffers), 2.7 * len(settings)))
    axes = fig.subplots(len(settings), len(buffers), squeeze=False, gridspec_kw={"hspace": 0.55})
    for (setting, buf), g in grids.items():
        ax = axes[settings.index(setting), buffers.index(buf)]
        im = ax.imshow(g, cmap="RdBu", vmin=-30, vmax=30, origin="lower")
        for (y, x), v in np.ndenumerate(g):
            if np.isfinite(v):
                ax.text(x, y, f"{v:+.0f}", ha="center", va="center", fontsize=7)
        ax.set(xticks=range(len(lrs)), xticklabels=[f"{v:g}" for v in lrs], yticks=range(len(us)),
               yticklabels=us, title=f"{setting}, {buf}", xlabel="lr scale",
               ylabel="gradient steps U" if buffers.index(buf) == 0 else None)
    fig.colorbar(im, ax=axes.ravel().tolist(), label="success - frozen (points)")
    out = io.BytesIO()  # not atomic_write_figure: its tight layout does not fit a shared colour bar
    fig.savefig(out, format="png", dpi=110)
    atomic_write_bytes(path, out.getvalue())
    return grids


def latency_bars(rows: list[dict], path: Path) -> None:
    """Median ms per MPC step and episode, planning plus adapting, a bar per method and a panel per (setting,
    planner), each bar labelled with the median replans to success (:func:`replans_both` where there is one)."""
    from matplotlib.figure import Figure

    panels = list(dict.fromkeys((r["setting"], r["planner"]) for r in rows))
    cols = min(4, len(panels))
    n = max(sum((r["setting"], r["planner"]) == p for r in rows) for p in panels)
    fig = Figure(figsize=(3.6 * cols, 1.2 + 0.3 * n * math.ceil(len(panels) / cols)))
    axes = fig.subplots(math.ceil(len(panels) / cols), cols, squeeze=False)
    for ax, (setting, planner) in zip(axes.flat, panels):
        mine = [r for r in rows if (r["setting"], r["planner"]) == (setting, planner)]
        y = np.arange(len(mine))[::-1]
        plan = np.array([r["plan_ms"] or 0.0 for r in mine])
        adapt = np.array([r["adapt_ms"] or 0.0 for r in mine])
        ax.barh(y, plan, color="0.7", label="plan")
        ax.barh(y, adapt, left=plan, color="tab:red", label="adapt")
        for yi, total, r in zip(y, plan + adapt, mine):
            both = r.get("replans_both") or {}
            label = (f" {both['adapted']:g} (frozen {both['frozen']:g})" if both.get("episodes") else
                     "" if r["replans_to_success"] is None else f" {r['replans_to_success']:g}")
            ax.text(total, yi, label, va="center", fontsize=7)
        ax.set(yticks=y, yticklabels=[r["method"] for r in mine], title=f"{setting}, {planner.upper()}",
               xlabel="ms per MPC step and episode")
        ax.set_xlim(0, 1.35 * max(float((plan + adapt).max()), 1e-9))
        ax.tick_params(axis="y", labelsize=7)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    fig.suptitle("planning + adaptation time; numbers: median replans to success (a method's on the problems it and "
                 "frozen both solve, frozen's there in brackets)", fontsize=9)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    atomic_write_figure(fig, path)




def plot_data_scale(rows: list[dict], path: Path) -> None:
    """Top: success against trajectories per shape, a line per (K, method), seen and unseen shapes side by
    side. Bottom: the same as K x trajectories-per-shape heatmaps, one per (seen / unseen, method), like the
    paper's; a model with no finished shape of a group is left blank."""
    from matplotlib.figure import Figure

    methods = list(dict.fromkeys(r["method"] for r in rows))
    ks = sorted({r["K"] for r in rows})
    ns = sorted({r["trajectories"] // r["K"] for r in rows})
    cols = 2 * len(methods)
    fig = Figure(figsize=(2.6 * cols, 6.0))
    grid = fig.add_gridspec(2, cols)
    for i, part in enumerate(("seen", "unseen")):
        ax = fig.add_subplot(grid[0, i * len(methods):(i + 1) * len(methods)])
        for (k, method) in dict.fromkeys((r["K"], r["method"]) for r in rows):
            sel = sorted((r for r in rows if (r["K"], r["method"]) == (k, method) and r[part] is not None),
                         key=lambda r: r["trajectories"])
            ax.plot([r["trajectories"] / k for r in sel], [100 * r[part] for r in sel], "o-" if method != "frozen"
                    else "o--", color=method_colour(method), alpha=0.4 + 0.6 * k / 4, label=f"K={k} {method}")
        ax.set(xscale="log", xlabel="trajectories per shape", title=f"{part} shapes", ylim=(0, 100),
               ylabel="success %" if i == 0 else None)
        ax.set_xticks(ns, [str(n) for n in ns], minor=False)
        ax.minorticks_off()
        ax.legend(fontsize=6)
        for j, method in enumerate(methods):
            g = np.full((len(ks), len(ns)), np.nan)
            for r in rows:
                if r["method"] == method and r[part] is not None:
                    g[ks.index(r["K"]), ns.index(r["trajectories"] // r["K"])] = 100 * r[part]
            hm = fig.add_subplot(grid[1, i * len(methods) + j])
            hm.imshow(g, cmap="viridis", vmin=0, vmax=100, origin="lower", aspect="auto")
            for (y, x), v in np.ndenumerate(g):
                if np.isfinite(v):
                    hm.text(x, y, f"{v:.0f}", ha="center", va="center", fontsize=8, color="w" if v < 60 else "k")
            hm.set(xticks=range(len(ns)), xticklabels=ns, yticks=range(len(ks)), yticklabels=ks,
                   title=f"{part}, {method}", xlabel="trajectories per shape", ylabel="K shapes" if i + j == 0 else None)
    atomic_write_figure(fig, path)


FIGURES = {"curves": plot, "heatmaps": heatmaps, "latency": latency_bars}
"""an Experiment's figure names -> the function that draws it from the table rows"""
