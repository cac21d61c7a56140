"""Wall time of one small evaluation grid through the sweep runner: 1 local worker, 2 local workers and (if Ray
is installed) a local Ray instance with 2 CPUs; each run from scratch in its own directory.

Usage: python benchmarks/sweep_speedup.py [--cells 4] [--episodes 4] [--max-steps 4]
Cells are evaluations of the shipped pusht model (frozen, CEM 64 samples x 3 iterations, tuning seeds 100+),
so each takes seconds. A one-cell warm-up sweep first starts the pool's forkserver (imports once per process),
and Ray's start-up (``ray.init``) is not timed. The run records the load average: on a shared machine other
processes take cores too. Writes benchmarks/results/sweep_speedup.json.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from adajepa_mini.settings import set_threads
from adajepa_mini.shipped import ShippedBundle
from adajepa_mini.sweep import Cell, run_sweep
from common import report


def grid(cells: int, episodes: int, max_steps: int) -> list[Cell]:
    """``cells`` evaluate cells of the shipped pusht model, one tuning seed each."""
    mpc = {"max_steps": max_steps, "cem": {"samples": 64, "topk": 8, "iterations": 3}}
    return [Cell(f"seed{100 + i}", "adajepa_mini.cells:evaluate_cell",
                 {"eval": {"checkpoint": str(ShippedBundle("pusht").checkpoint), "seeds": [100 + i],
                           "episodes": episodes, "batch": episodes, "mpc": mpc}}) for i in range(cells)]


def main() -> None:
    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI sets it
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cells", type=int, default=4)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--max-steps", type=int, default=4)
    args = p.parse_args()
    cells = grid(args.cells, args.episodes, args.max_steps)
    runs = {"local, 1 worker": {"workers": 1}, "local, 2 workers": {"workers": 2}}
    try:
        import ray
        runs["ray, 2 CPUs"] = {"executor": "ray"}
    except ImportError:
        ray = None
    out, load = {}, {"before": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        run_sweep(cells[:1], Path(tmp) / "warm-up", workers=1, progress=False)  # starts the forkserver: not timed
        for name, kw in runs.items():
            if kw.get("executor") == "ray":
                ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
            t0 = time.perf_counter()
            s = run_sweep(cells, Path(tmp) / name.replace(" ", "").replace(",", "-"), progress=False, **kw)
            wall = time.perf_counter() - t0
            if kw.get("executor") == "ray":
                ray.shutdown()
            assert len(s["done"]) == len(cells), s["errors"]
            out[name] = {"wall_s": round(wall, 2), "cell_s_sum": round(sum(s["cell_wall_s"].values()), 2)}
    load["after"] = os.getloadavg()[0]
    base = out["local, 1 worker"]["wall_s"]
    for v in out.values():
        v["speedup_vs_1_worker"] = round(base / v["wall_s"], 2)
    report("sweep_speedup", {"cells": args.cells, "episodes": args.episodes, "max_steps": args.max_steps,
                             "cores": os.cpu_count(), "load_average_1min": load, "runs": out})


if __name__ == "__main__":
    main()
