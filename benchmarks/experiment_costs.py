"""What each named experiment grid costs in core-hours on this machine, from the cell times of the grids already run.

Usage: python benchmarks/experiment_costs.py [--workers 2 16 64]
Reads the ``cell_wall_s`` of every ``results/<experiment>/summary.json`` (seconds per cell: 50 episodes of 30 MPC
steps on 1 torch thread, two cells at a time on this machine's 2 cores) and classes each cell by environment
family (PointMaze, or PushT / PushObj), planner and method kind (frozen, LoRA, a layer preset). A cell of a grid is
then priced at its own measured time, or else at the median of its class, times its gradient steps U for the
adaptive part (frozen + U x (adapted - frozen)). A class with no measured cell (once: CEM on PushT / PushObj) takes the
PointMaze median of its planner and kind, scaled by the two families' ratio for GD cells of that kind; one with
no cell of its planner and kind anywhere (CEM LoRA) takes its family's frozen CEM time times the GD ratio of the
kind to frozen. Wall time on
N workers is core-hours / N (cells are independent; the last round's stragglers are ignored), but never less
than the grid's longest cell. ``data-scale`` is priced by its evaluation cells only (9 models x 7 shapes x 2
methods x 3 seeds), not its 9 trainings, which run first.
Writes benchmarks/results/experiment_costs.json.
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from adajepa_mini.experiments import EXPERIMENTS, data_scale_experiment, grid
from common import report

RESULTS = Path(__file__).resolve().parents[1] / "results"


def kind(cell) -> tuple[str, str, str]:
    """(family, planner, method kind) of an evaluate cell."""
    ev, adapt = cell.spec["eval"], cell.spec["adapt"]
    family = "pointmaze" if ev.get("env") == "pointmaze" else "push"
    preset = adapt.get("preset", "frozen")
    return family, ev["mpc"]["planner"], "frozen" if preset == "frozen" else "lora" if preset == "lora" else "adapted"


def measured_times() -> dict[str, float]:
    """Cell id -> seconds, over every experiment already run (a cell run in two grids keeps its first time)."""
    out: dict[str, float] = {}
    for path in sorted(RESULTS.glob("*/summary.json")):
        summary = json.loads(path.read_text())
        if summary.get("format") == "adajepa_mini.sweep" and "-quick" not in path.parent.name:
            for cid, s in summary["cell_wall_s"].items():
                out.setdefault(cid, s)
    return out


def class_medians(times: dict[str, float]) -> dict[tuple[str, str, str], float]:
    """Median seconds per (family, planner, kind) over the measured cells of the named grids (U = 1 only)."""
    by: dict[tuple[str, str, str], list[float]] = {}
    for exp in EXPERIMENTS.values():
        for _, c in grid(exp):
            if c.id in times and c.spec["adapt"].get("steps", 1) == 1:
                by.setdefault(kind(c), []).append(times[c.id])
    return {k: statistics.median(v) for k, v in by.items()}


def price(k: tuple[str, str, str], steps: int, med: dict[tuple[str, str, str], float]) -> float:
    """Estimated seconds of one cell of kind ``k`` with ``steps`` gradient steps per MPC step."""
    def base(kk):
        if kk in med:
            return med[kk]
        family, planner, what = kk
        other = "pointmaze" if family == "push" else "push"
        if (other, planner, what) in med:
            return med[(other, planner, what)] * med[(family, "gd", what)] / med[(other, "gd", what)]
        return base((family, planner, "frozen")) * med[(family, "gd", what)] / med[(family, "gd", "frozen")]
    frozen = base((k[0], k[1], "frozen"))
    return frozen if k[2] == "frozen" else frozen + steps * (base(k) - frozen)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workers", type=int, nargs="+", default=[2, 16, 64])
    args = p.parse_args()
    times = measured_times()
    med = class_medians(times)
    rows = {}
    for name, exp in {**EXPERIMENTS, "data-scale": data_scale_experiment(False)}.items():
        cells = [c for _, c in grid(exp, checkpoints=RESULTS / "data-scale" / "work")]
        run = [c for c in cells if c.id in times]
        each = [times[c.id] if c.id in times else price(kind(c), c.spec["adapt"].get("steps", 1), med)
                for c in cells]
        not_run_s = sum(e for c, e in zip(cells, each) if c.id not in times)
        rows[name] = {"cells": len(cells), "cells_measured": len(run), "core_h": round(sum(each) / 3600, 2),
                      "core_h_not_run": round(not_run_s / 3600, 2), "longest_cell_h": round(max(each) / 3600, 2)}
    rows["data-scale"]["note"] = "evaluations only; plus 9 trainings of 2,500 steps"
    for r in rows.values():
        r["wall_h"] = {str(n): round(max(r["core_h"] / n, r["longest_cell_h"]), 2) for n in args.workers}
    total = round(sum(r["core_h"] for r in rows.values()), 1)
    left = round(sum(r["core_h_not_run"] for r in rows.values()), 1)
    print("| experiment | cells | measured | core-hours | " + " | ".join(f"wall h, {n} workers" for n in args.workers)
          + " |\n|" + "---|" * (4 + len(args.workers)))
    for name, r in rows.items():
        print(f"| {name} | {r['cells']} | {r['cells_measured']} | {r['core_h']:.1f} | "
              + " | ".join(f"{r['wall_h'][str(n)]:.1f}" for n in args.workers) + " |")
    print(f"all: {total} core-hours; not yet run: {left}")
    report("experiment_costs", {"class_median_s": {"/".join(k): round(v, 1) for k, v in sorted(med.items())},
                                "experiments": rows, "core_h_all": total, "core_h_not_run": left})


if __name__ == "__main__":
    main()
