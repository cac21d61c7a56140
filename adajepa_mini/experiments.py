"""The paper's main results and ablations as one-command experiments on the sweep runner (issue 20).

``python -m adajepa_mini experiment NAME [--quick] [--out DIR] [--workers N | --ray-address ADDRESS]``

An :class:`Experiment` is settings (what the episodes face: a checkpoint, a maze or shape, a shift) x planners
x methods (``frozen`` and adaptation presets, the paper's loop: an update after every MPC step) x evaluation
seeds. Every (setting, planner, method, seed) is one :mod:`adajepa_mini.sweep` cell, an ``evaluate`` of 50
fixed start/goal pairs (``cells:evaluate_cell``), so a grid resumes where it stopped and spreads over a
process pool or a Ray cluster. Episodes run 30 MPC steps: success within 20 steps, what the tables elsewhere
report, is read from the same episodes, and the 30-step cumulative-success curves are the paper's plots.

Writes under ``results/NAME/`` (``--quick``: ``results/NAME-quick/``): ``cells/`` (one JSON per cell),
``summary.json`` (the sweep's), ``experiment.json`` (per setting, planner and method: success at 20 and 30
steps with Wilson intervals, paired counts against frozen with McNemar's p, the cumulative curve),
``table.md`` and ``curves.png``. ``--quick`` runs every cell on 4 episodes of one seed, 5 MPC steps and
small planners: minutes, for a smoke test; its numbers mean nothing.
"""
from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .compare import paired
from .evaluation import wilson_interval
from .reports import method_colour
from .shipped import shipped_dir
from .storage import atomic_write_bytes, atomic_write_json
from .sweep import Cell, run_sweep
from .validation import check_choice

MAX_STEPS, REPORT_STEPS = 30, 20
SEEDS, EPISODES = (0, 1, 2), 50
QUICK = {"seeds": (0,), "episodes": 4, "mpc": {"max_steps": 5, "cem": {"samples": 32, "topk": 5, "iterations": 2},
                                               "gd": {"steps": 10}}}
"""what ``--quick`` changes: one seed, 4 episodes, 5 MPC steps, small planners"""
PAPER_PRESETS = ("predlast+enclast", "predfirst+enclast")
ALL_PRESETS = ("predlast+enclast", "predfirst+enclast", "predfirstlast+enclast", "predlast+encfirst",
               "predlast+encfrozen", "lora")


@dataclass(frozen=True)
class Setting:
    """What the episodes of one table row face: EvalConfig fields (checkpoint as a shipped file stem)."""

    label: str
    """row name in the table"""
    model: str
    """shipped checkpoint stem (adajepa_mini/checkpoints/<model>.pt)"""
    eval: dict = field(default_factory=dict)
    """EvalConfig fields: env, maze, mass_scale, damping_scale, shape, shift"""


@dataclass(frozen=True)
class Experiment:
    """A grid of settings x planners x methods x seeds, and what it is for."""

    about: str
    """one line for ``experiment --help``"""
    settings: tuple[Setting, ...]
    """table rows"""
    methods: tuple[str, ...] = ("frozen", *PAPER_PRESETS)
    """frozen and the adaptation presets compared with it"""
    planners: tuple[str, ...] = ("cem", "gd")
    """latent planners"""


MAZE = {"env": "pointmaze", "maze": "medium"}
EXPERIMENTS: dict[str, Experiment] = {
    "dynamics-shift": Experiment(
        "PointMaze medium maze: default, low mass 0.2, high damping 20 and 50 (Table 1, dynamics)",
        (Setting("medium", "pointmaze", MAZE), Setting("mass 0.2", "pointmaze", {**MAZE, "mass_scale": 0.2}),
         Setting("damping 20", "pointmaze", {**MAZE, "damping_scale": 20.0}),
         Setting("damping 50", "pointmaze", {**MAZE, "damping_scale": 50.0}))),
    "layout-shift": Experiment(
        "PointMaze: the 5 held-out 8x8 layouts with the diverse-layout model (Table 1, unseen mazes)",
        (Setting("unseen layouts", "pointmaze_diverse", {"env": "pointmaze", "maze": "heldout"}),)),
    "shape-shift": Experiment(
        "PushObj: the 4 training shapes and the 3 unseen ones (Table 2)",
        tuple(Setting(s, "pushobj", {"shape": s}) for s in ("T", "L", "Z", "+", "I", "smallT", "square"))),
    "visual-shift": Experiment(
        "PushT: clean frames, the paper's visual corruptions and a colour change (Table 3)",
        tuple(Setting(s or "clean", "pusht", {"shift": s} if s else {})
              for s in (None, "dark", "snp5", "blur", "red_block"))),
    "ablation-layers": Experiment(
        "which layers adapt: every preset on one setting of each shift family (GD)",
        (Setting("damping 50", "pointmaze", {**MAZE, "damping_scale": 50.0}),
         Setting("unseen layouts", "pointmaze_diverse", {"env": "pointmaze", "maze": "heldout"}),
         Setting("shape I", "pushobj", {"shape": "I"}), Setting("dark", "pusht", {"shift": "dark"})),
        methods=("frozen", *ALL_PRESETS), planners=("gd",)),
}
"""the experiments by name"""


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", text).strip("_")


def cells(exp: Experiment, quick: bool = False, checkpoints: Path | None = None) -> list[Cell]:
    """The experiment's grid, one cell per (setting, planner, method, seed)."""
    folder = checkpoints or shipped_dir()
    size = QUICK if quick else {"seeds": SEEDS, "episodes": EPISODES, "mpc": {"max_steps": MAX_STEPS}}
    out = []
    for s in exp.settings:
        for planner in exp.planners:
            for method in exp.methods:
                mpc = {k: v for k, v in size["mpc"].items() if k not in {"cem", "gd"} - {planner}}
                for seed in size["seeds"]:
                    ev = {"checkpoint": str(folder / f"{s.model}.pt"), **s.eval, "episodes": size["episodes"],
                          "batch": size["episodes"], "seeds": [seed], "mpc": {**mpc, "planner": planner}}
                    spec = {"eval": ev, "adapt": {"preset": method, "gate": 0.0}}
                    out.append(Cell(f"{slug(s.label)}-{planner}-{slug(method)}-s{seed}",
                                    "adajepa_mini.cells:evaluate_cell", spec))
    return out


def success_within(episodes: list[dict], steps: int) -> list[bool]:
    return [bool(e["success"]) and e["mpc_steps"] <= steps for e in episodes]


def rate(hits: list[bool]) -> dict[str, Any]:
    k, n = sum(hits), len(hits)
    lo, hi = wilson_interval(k, n)
    return {"success": k / n if n else 0.0, "ci95": [round(lo, 4), round(hi, 4)], "solved": k, "episodes": n}


def summarise(exp: Experiment, grid: list[Cell], results: dict[str, Any], max_steps: int) -> list[dict]:
    """One row per (setting, planner, method): success at 20 and max_steps steps, paired counts vs frozen."""
    by_row: dict[tuple[str, str, str], list[dict]] = {}
    for c in grid:
        if c.id in results:
            s = next(s for s in exp.settings if c.id.startswith(slug(s.label) + "-"))
            key = (s.label, c.spec["eval"]["mpc"]["planner"], c.spec["adapt"]["preset"])
            by_row.setdefault(key, []).extend(results[c.id]["episodes"])
    rows = []
    for (label, planner, method), eps in by_row.items():
        report = min(REPORT_STEPS, max_steps)
        row = {"setting": label, "planner": planner, "method": method,
               f"at{report}": rate(success_within(eps, report)), f"at{max_steps}": rate(success_within(eps, max_steps)),
               "cumulative": cumulative_success_of(eps, max_steps)}
        frozen = by_row.get((label, planner, "frozen"))
        if method != "frozen" and frozen:
            row["paired"] = paired({"episodes": frozen}, {"episodes": eps})
        rows.append(row)
    return rows


def cumulative_success_of(episodes: list[dict], max_steps: int) -> list[float]:
    """Fraction solved by each MPC step 1 .. max_steps (the records' own mpc_steps and success)."""
    steps = np.array([e["mpc_steps"] if e["success"] else math.inf for e in episodes])
    return [round(float((steps <= t).mean()), 4) for t in range(1, max_steps + 1)]


def table(rows: list[dict], max_steps: int) -> list[str]:
    report = min(REPORT_STEPS, max_steps)
    lines = [f"| setting | planner | method | success % at {report} steps (95% CI) | at {max_steps} steps | "
             "only adapted / only frozen (McNemar p) |", "|---|---|---|---|---|---|"]
    for r in rows:
        a, b = r[f"at{report}"], r[f"at{max_steps}"]
        p = r.get("paired")
        pair = f"{p['only_adapted']} / {p['only_frozen']} (p={p['mcnemar_p']:.2f})" if p else ""
        lines.append(f"| {r['setting']} | {r['planner']} | {r['method']} | {100 * a['success']:.1f} "
                     f"({100 * a['ci95'][0]:.0f}-{100 * a['ci95'][1]:.0f}) | {100 * b['success']:.1f} | {pair} |")
    return lines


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
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())


def run_experiment(name: str, quick: bool = False, out: str | Path | None = None, progress: bool = True,
                   command: str = "", experiment: Experiment | None = None, checkpoints: Path | None = None,
                   **sweep: Any) -> dict[str, Any]:
    """Run (or resume) experiment ``name`` and write its results; returns the experiment summary (with ``out``).
    ``command``: the command line, recorded beside the table; ``experiment`` / ``checkpoints`` replace the named
    grid and the shipped checkpoint folder (tests)."""
    exp = experiment or EXPERIMENTS[check_choice("name", name, tuple(EXPERIMENTS), kind="experiment")]
    out = Path(out or f"results/{name}{'-quick' if quick else ''}")
    grid = cells(exp, quick, checkpoints)
    summary = run_sweep(grid, out, progress=progress, **sweep)
    max_steps = (QUICK if quick else {"mpc": {"max_steps": MAX_STEPS}})["mpc"]["max_steps"]
    rows = summarise(exp, grid, summary["results"], max_steps)
    result = {"experiment": name, "about": exp.about, "quick": quick, "command": command, "max_steps": max_steps,
              "cells": len(grid), "failed": summary["failed"], "rows": rows, "out": str(out)}
    atomic_write_json(out / "experiment.json", result)
    lines = [f"# {name}{' (quick: the numbers mean nothing)' if quick else ''}", "", exp.about, "",
             *table(rows, max_steps), ""]
    if summary["failed"]:
        lines += [f"Failed cells (rerun the command to retry them): {', '.join(summary['failed'])}", ""]
    lines += [f"Made by: `{command}`" if command else "", ""]
    atomic_write_bytes(out / "table.md", "\n".join(lines).encode())
    if rows:
        plot(rows, out / "curves.png")
    return result
