"""The paper's main results and ablations as one-command experiments on the sweep runner (issue 20).

``python -m adajepa_mini experiment NAME [--quick] [--out DIR] [--workers N | --ray-address ADDRESS]``

An :class:`Experiment` is settings (what the episodes face: a checkpoint, a maze or shape, a shift) x planners
x methods (``frozen`` and adaptation presets, the paper's loop: an update after every MPC step) x evaluation
seeds. Every (setting, planner, method, seed) is one :mod:`adajepa_mini.sweep` cell, an ``evaluate`` of 50
fixed start/goal pairs (``cells:evaluate_cell``), so a grid resumes where it stopped and spreads over a
process pool or a Ray cluster. Episodes run 30 MPC steps: success within 20 steps, what the tables elsewhere
report, is read from the same episodes, and the 30-step cumulative-success curves are the paper's plots.

Writes under ``results/NAME/`` (``--quick``: ``results/NAME-quick/``): ``cells/`` (one JSON per cell),
``archive/`` (their slim gzipped copies, restored from on a fresh checkout; committed packed as
``archive.json.xz``: ``python -m adajepa_mini.packs archive results/NAME``), ``summary.json``
(the sweep's), ``experiment.json`` (per setting, planner and method: success at 20 and 30 steps with Wilson
intervals, paired counts against frozen with McNemar's p, the cumulative curve),
``table.md`` and the Experiment's ``figures`` (``curves.png``; ``heatmaps.png``, ``latency.png``). ``--quick``
runs every cell on 4 episodes of one seed, 5 MPC steps and small planners: minutes, for a smoke test; its
numbers mean nothing. The rows' statistics and the table are :mod:`adajepa_mini.experiment_stats`.
"""
from __future__ import annotations

import json
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .adaptation.config import AdaptConfig
from .compare import paired
from .evaluation import cumulative_success
from .experiment_stats import (REPORT_STEPS, latency, rate, replans_both, seed_groups,  # noqa: F401
                               success_within, table)
from .grid_figures import FIGURES, plot_data_scale
from .shipped import shipped_dir
from .storage import atomic_write_bytes, atomic_write_json
from .sweep import Cell, check_reuse, open_sweep_dir, run_sweep, unfinished
from .validation import check_choice

MAX_STEPS = 30
SEEDS, EPISODES = (0, 1, 2), 50
QUICK = {"seeds": (0,), "episodes": 4, "mpc": {"max_steps": 5, "cem": {"samples": 32, "topk": 5, "iterations": 2},
                                               "gd": {"steps": 10}}}
"""what ``--quick`` changes: one seed, 4 episodes, 5 MPC steps, small planners"""
PAPER_PRESETS = ("predlast+enclast", "predfirst+enclast")
ALL_PRESETS = ("predlast+enclast", "predfirst+enclast", "predfirstlast+enclast", "predlast+encfirst",
               "predlast+encfrozen", "lora")
Method = tuple[str, dict]
"""a table row's method: its label and the AdaptConfig fields it sets (the paper's loop, gate 0, under them)"""


def presets(*names: str) -> tuple[Method, ...]:
    """Methods that are adaptation presets at their defaults (``frozen`` included)."""
    return tuple((n, {"preset": n}) for n in names)


def without_defaults(adapt: dict) -> dict:
    """``adapt`` less the AdaptConfig fields it sets to their defaults (``preset`` kept): a variant that is a
    preset at its defaults gets the preset's spec, so its cells are the ones other grids ran (``--reuse``)."""
    default = AdaptConfig()
    return {k: v for k, v in adapt.items() if k == "preset" or getattr(default, k) != v}


def lr_steps_buffer(preset: str = "predlast+enclast") -> tuple[Method, ...]:
    """The paper's Figure-5 style ablation: lr scale x gradient steps U x buffer, and stop-gradient off."""
    buffers = {"none": {"buffer": "none"}, "recent5": {"buffer": "recent", "buffer_size": 5},
               "recent10": {"buffer": "recent", "buffer_size": 10}, "hard5": {"buffer": "hard", "buffer_size": 5}}
    grid = tuple((f"lr{lr:g}-U{u}-{b}", without_defaults({"preset": preset, "lr_scale": lr, "steps": u, **kw}))
                 for b, kw in buffers.items() for u in (1, 2, 3) for lr in (0.3, 1.0, 3.0))
    return presets("frozen") + grid + (("no stop-grad", {"preset": preset, "stop_grad": False}),)


@dataclass(frozen=True)
class Setting:
    """What the episodes of one table row face: EvalConfig fields (checkpoint as a file stem)."""

    label: str
    """row name in the table"""
    model: str
    """checkpoint stem in the checkpoint folder (the shipped one: adajepa_mini/checkpoints/<model>.pt)"""
    eval: dict = field(default_factory=dict)
    """EvalConfig fields: env, maze, mass_scale, damping_scale, shape, shift"""


@dataclass(frozen=True)
class Experiment:
    """A grid of settings x planners x methods x seeds, and what it is for."""

    about: str
    """one line for ``experiment --help``"""
    settings: tuple[Setting, ...]
    """table rows"""
    methods: tuple[Method, ...] = presets("frozen", *PAPER_PRESETS)
    """frozen (first) and the adaptation methods compared with it"""
    planners: tuple[str, ...] = ("cem", "gd")
    """latent planners"""
    figures: tuple[str, ...] = ("curves",)
    """what it draws besides table.md: curves (cumulative success), heatmaps (lr x U gains), latency (ms bars)"""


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
        methods=presets("frozen", *ALL_PRESETS), planners=("gd",)),
    "ablation-lr-steps-buffer": Experiment(
        "predlast+enclast: lr scale x gradient steps x buffer, and stop-gradient off, on a seen and an unseen "
        "shape (GD)",
        (Setting("shape T", "pushobj", {"shape": "T"}), Setting("square", "pushobj", {"shape": "square"})),
        methods=lr_steps_buffer(), planners=("gd",), figures=("curves", "heatmaps")),
    "latency": Experiment(
        "ms per replan (planning vs adaptation) and replans to success of every preset, CEM and GD, on one "
        "setting of each environment family",
        (Setting("damping 50", "pointmaze", {**MAZE, "damping_scale": 50.0}),
         Setting("dark", "pusht", {"shift": "dark"})),
        methods=presets("frozen", *ALL_PRESETS), figures=("curves", "latency")),
}
"""the experiments by name"""


def slug(text: str) -> str:
    """``text`` as part of a cell id (a file name): other characters become ``_``; a leading ``+`` (shape "+")
    is spelled ``plus``, since an id starts with a letter or digit."""
    return re.sub(r"^\+", "plus", re.sub(r"[^A-Za-z0-9.+-]+", "_", text).strip("_"))


def grid(exp: Experiment, quick: bool = False,
         checkpoints: Path | None = None) -> list[tuple[tuple[str, str, str], Cell]]:
    """((setting, planner, method) row, cell) per (setting, planner, method, seed) of the experiment."""
    folder = checkpoints or shipped_dir()
    size = QUICK if quick else {"seeds": SEEDS, "episodes": EPISODES, "mpc": {"max_steps": MAX_STEPS}}
    out = []
    for s in exp.settings:
        for planner in exp.planners:
            mpc = {k: v for k, v in size["mpc"].items() if k not in {"cem", "gd"} - {planner}}
            for label, adapt in exp.methods:
                for seed in size["seeds"]:
                    ev = {"checkpoint": str(folder / f"{s.model}.pt"), **s.eval, "episodes": size["episodes"],
                          "batch": size["episodes"], "seeds": [seed], "mpc": {**mpc, "planner": planner}}
                    spec = {"eval": ev, "adapt": {"gate": 0.0, **adapt}}
                    cid = f"{slug(s.label)}-{planner}-{slug(label)}-s{seed}"
                    out.append(((s.label, planner, label), Cell(cid, "adajepa_mini.cells:evaluate_cell", spec)))
    return out


def cells(exp: Experiment, quick: bool = False, checkpoints: Path | None = None) -> list[Cell]:
    """The experiment's grid, one cell per (setting, planner, method, seed)."""
    return [c for _, c in grid(exp, quick, checkpoints)]


def summarise(exp: Experiment, rows_cells: list[tuple[tuple[str, str, str], Cell]], results: dict[str, Any],
              max_steps: int) -> list[dict]:
    """One row per (setting, planner, method): success at 20 and max_steps steps, paired counts vs frozen."""
    by_row: dict[tuple[str, str, str], list[dict]] = {}
    adapt = dict(exp.methods)
    for key, c in rows_cells:
        if c.id in results:
            by_row.setdefault(key, []).extend(results[c.id]["episodes"])
    frozen_label = exp.methods[0][0]
    rows = []
    for (label, planner, method), eps in by_row.items():
        report = min(REPORT_STEPS, max_steps)
        row = {"setting": label, "planner": planner, "method": method, "adapt": adapt[method],
               f"at{report}": rate(success_within(eps, report)), f"at{max_steps}": rate(success_within(eps, max_steps)),
               "cumulative": [round(float(x), 4) for x in cumulative_success(eps, max_steps)], **latency(eps)}
        frozen = by_row.get((label, planner, frozen_label))
        if method != frozen_label and frozen:
            row["paired"] = paired({"episodes": frozen}, {"episodes": eps})
            row["replans_both"] = replans_both(frozen, eps)
        rows.append(row)
    return rows


# --- data scale: one model per (shapes K, trajectories per shape), each evaluated on seen and unseen shapes

DATA_SCALE = {"K": (1, 2, 4), "per_shape": (125, 250, 500), "train_steps": 2500, "preset": "rope", "batch_size": 32,
              "shapes": ("T", "L", "Z", "+"), "unseen": ("I", "smallT", "square"), "planner": "gd",
              "methods": ("frozen", "predlast+enclast")}
"""the CPU-sized ladder: K of the 4 training shapes (T first) x trajectories per shape, a fixed step count (so
the larger sets are seen fewer times, as a fixed compute budget would), GD, frozen vs the default preset"""
DATA_SCALE_QUICK = {"K": (1, 2), "per_shape": (8,), "train_steps": 4, "preset": "tiny_rope", "batch_size": 8,
                    "shapes": ("T", "L"), "unseen": ("I",)}


def _data_scale(quick: bool) -> dict[str, Any]:
    return {**DATA_SCALE, **(DATA_SCALE_QUICK if quick else {})}


def data_scale_models(quick: bool, root: Path) -> list[Cell]:
    """One training cell per (K, trajectories per shape): its data and run go under ``root/work/<id>``."""
    c = _data_scale(quick)
    return [Cell(f"K{k}-n{n}", "adajepa_mini.cells:collect_and_train_cell",
                 {"root": str(root / "work" / f"K{k}-n{n}"),
                  "collect": {"shapes": list(c["shapes"][:k]), "trajectories": k * n, "seed": 0},
                  "train": {"steps": c["train_steps"], "preset": c["preset"], "batch_size": c["batch_size"],
                            "reconstruction_weight": 1.0, "probe": False}})
            for k in c["K"] for n in c["per_shape"]]


def data_scale_experiment(quick: bool, goals: Path | None = None) -> Experiment:
    """The evaluations: every model x every shape (goals: the shipped PushObj test split) x frozen / adapted x
    seed, each an ordinary evaluate cell of the model's checkpoint (``work/<model>/run/model.pt``)."""
    c = _data_scale(quick)
    goals = str(goals or shipped_dir() / "pushobj_test.npz")
    models = [f"K{k}-n{n}" for k in c["K"] for n in c["per_shape"]]
    return Experiment("PushObj models on K in {1, 2, 4} shapes x 125-500 trajectories per shape, frozen vs "
                      "adapted on seen and unseen shapes",
                      tuple(Setting(f"{m} {shape}", f"{m}/run/model", {"shape": shape, "data": goals})
                            for m in models for shape in c["shapes"] + c["unseen"]),
                      methods=presets(*c["methods"]), planners=(c["planner"],), figures=())


def data_scale_rows(exp_rows: list[dict], models: list[Cell], validation: dict[str, dict],
                    max_steps: int) -> list[dict]:
    """Per model and method: mean success (at 20 steps) over its training shapes (seen) and over the others
    (unseen), from the per-shape rows; ``by_shape`` holds the shapes finished so far."""
    report = min(REPORT_STEPS, max_steps)
    rows = []
    for m in models:
        seen = set(m.spec["collect"]["shapes"])
        for method in dict.fromkeys(r["method"] for r in exp_rows):
            by = {r["setting"].split(" ", 1)[1]: r[f"at{report}"]["success"] for r in exp_rows
                  if r["setting"].split(" ", 1)[0] == m.id and r["method"] == method}
            if not by:
                continue
            part = {g: [v for s, v in by.items() if (s in seen) == (g == "seen")] for g in ("seen", "unseen")}
            rows.append({"model": m.id, "K": len(seen), "trajectories": m.spec["collect"]["trajectories"],
                         "method": method, **{g: float(np.mean(v)) if v else None for g, v in part.items()},
                         "by_shape": by, "val_pred": validation.get(m.id, {}).get("val_pred")})
    return rows


def train_data_scale_models(models: list[Cell], exp_cells: list[Cell], out: Path, only: str | None,
                            progress: bool, **sweep: Any) -> dict[str, dict]:
    """Train (as a sweep in ``out/work/models``, not committed) the models that an unfinished evaluation cell
    picked by ``only`` needs and whose checkpoint is missing; returns every model's validation record known,
    kept in ``out/models.json`` (committed, so a fresh checkout still has them)."""
    needed = {Path(c.spec["eval"]["checkpoint"]) for c in unfinished(exp_cells, out, only)}
    todo = [m for m in models if (ckpt := Path(m.spec["root"]) / "run" / "model.pt") in needed and not ckpt.is_file()]
    known_path = out / "models.json"
    known = json.loads(known_path.read_text()) if known_path.is_file() else {}
    if todo:
        for m in todo:  # a record whose checkpoint is gone (work/ cleaned) is not a finished model
            (out / "work" / "models" / "cells" / f"{m.id}.json").unlink(missing_ok=True)
        trained = run_sweep(todo, out / "work" / "models", progress=progress,
                            **{k: v for k, v in sweep.items() if k != "reuse"})
        known |= {cid: r["validation"] for cid, r in trained["results"].items()}
        atomic_write_json(known_path, known)
        if trained["failed"]:
            print(f"data-scale: models that failed to train: {', '.join(trained['failed'])}", file=sys.stderr)
    return known


def run_data_scale(quick: bool = False, out: str | Path | None = None, progress: bool = True, command: str = "",
                   goals: Path | None = None, only: str | None = None, **sweep: Any) -> dict[str, Any]:
    """The data-scale study (``experiment data-scale``): trains the models the unfinished evaluation cells need,
    runs the evaluations as an experiment grid (per-shape rows, paired against frozen), then sums them up per
    model: the paper's claim to test is that a small-data adapted model beats the largest frozen one."""
    check_reuse(sweep.get("reuse"))  # before anything is written
    out = open_sweep_dir(out or f"results/data-scale{'-quick' if quick else ''}")
    exp, models = data_scale_experiment(quick, goals), data_scale_models(quick, out)
    exp_cells = cells(exp, quick, out / "work")
    validation = train_data_scale_models(models, exp_cells, out, only, progress, **sweep)
    max_steps = (QUICK if quick else {"mpc": {"max_steps": MAX_STEPS}})["mpc"]["max_steps"]

    def by_model(exp_rows: list[dict]) -> tuple[dict, list[str]]:
        rows = data_scale_rows(exp_rows, models, validation, max_steps)
        frozen = [r for r in rows if r["method"] == "frozen" and r["seen"] is not None]
        largest = max(frozen, key=lambda r: r["trajectories"], default=None)
        beats = [r["model"] for r in rows if largest and r["method"] != "frozen" and r["seen"] is not None
                 and r["trajectories"] < largest["trajectories"] and r["seen"] > largest["seen"]]
        lines = [f"Mean success % at {min(REPORT_STEPS, max_steps)} steps over the model's training shapes (seen) "
                 "and the others (unseen); per shape below.", "",
                 "| K shapes | trajectories | method | seen % | unseen % | shapes done | val_pred |",
                 "|---|---|---|---|---|---|---|"]
        pct = lambda v: "" if v is None else f"{100 * v:.1f}"  # noqa: E731
        for r in rows:
            val = "" if r["val_pred"] is None else f"{r['val_pred']:.4f}"
            lines.append(f"| {r['K']} | {r['trajectories']} | {r['method']} | {pct(r['seen'])} | "
                         f"{pct(r['unseen'])} | {len(r['by_shape'])} | {val} |")
        if largest:
            lines += ["", f"The paper's claim (a small-data adapted model beats the largest frozen one, "
                          f"{largest['model']}: {100 * largest['seen']:.1f}% on its seen shapes): "
                          + (f"met by {', '.join(beats)}." if beats else "not met by any smaller adapted model.")]
        if rows:
            plot_data_scale(rows, out / "data_scale.png")
        return ({"models": rows, "largest_frozen": largest and {k: largest[k] for k in ("model", "seen", "unseen")},
                 "smaller_adapted_beating_it": beats}, lines + [""])

    return run_experiment("data-scale", quick, out, progress, command, experiment=exp, checkpoints=out / "work",
                          summary_first=by_model, only=only, **sweep)


def run_experiment(name: str, quick: bool = False, out: str | Path | None = None, progress: bool = True,
                   command: str = "", experiment: Experiment | None = None, checkpoints: Path | None = None,
                   summary_first: Callable[[list[dict]], tuple[dict, list[str]]] | None = None,
                   **sweep: Any) -> dict[str, Any]:
    """Run (or resume) experiment ``name`` and write its results; returns the experiment summary (with ``out``).
    ``command``: the command line, recorded beside the table; ``experiment`` / ``checkpoints`` replace the named
    grid and the checkpoint folder (tests, data-scale); ``summary_first(rows)`` gives more summary keys and the
    lines that go before the table (data-scale's per-model means)."""
    if name == "data-scale" and experiment is None:
        return run_data_scale(quick, out, progress, command, **sweep)
    exp = experiment or EXPERIMENTS[check_choice("name", name, (*EXPERIMENTS, "data-scale"), kind="experiment")]
    out = Path(out or f"results/{name}{'-quick' if quick else ''}")
    rows_cells = grid(exp, quick, checkpoints)
    summary = run_sweep([c for _, c in rows_cells], out, progress=progress, archive=True, **sweep)
    max_steps = (QUICK if quick else {"mpc": {"max_steps": MAX_STEPS}})["mpc"]["max_steps"]
    rows = summarise(exp, rows_cells, summary["results"], max_steps)
    result = {"experiment": name, "about": exp.about, "quick": quick, "command": command, "max_steps": max_steps,
              "cells": len(rows_cells), "failed": summary["failed"], "not_run": summary["not_run"], "rows": rows,
              "out": str(out)}
    first, before = summary_first(rows) if summary_first else ({}, [])
    result |= first
    atomic_write_json(out / "experiment.json", result)
    lines = [f"# {name}{' (quick: the numbers mean nothing)' if quick else ''}", "", exp.about, "", *before,
             *table(rows, max_steps), ""]
    if summary["not_run"]:
        lines += [f"Partial: {len(summary['not_run'])} of {len(rows_cells)} cells not run yet (`--only` left them "
                  f"out; a row pools only its finished seeds): {', '.join(seed_groups(summary['not_run']))}", ""]
    if summary["reused_from"]:
        sources = sorted({str(Path(f).parent.parent) for f in summary["reused_from"].values()})
        lines += [f"{len(summary['reused_from'])} cells are copies of the same cells (same spec) finished in "
                  f"{', '.join(sources)} (`--reuse`).", ""]
    if summary["failed"]:
        lines += [f"Failed cells (rerun the command to retry them): {', '.join(summary['failed'])}", ""]
    lines += [f"Made by: `{command}`" if command else "", ""]
    atomic_write_bytes(out / "table.md", "\n".join(lines).encode())
    if rows:
        for name in exp.figures:
            FIGURES[name](rows, out / f"{name}.png")
    return result
