"""Shared helpers for the benchmark (and experiment) scripts: timing and JSON output."""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

import torch

from adajepa_mini.storage import atomic_write_json

RESULTS = Path(__file__).resolve().parent / "results"


def median_time(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def env_steps_per_second(env: Any, actions: np.ndarray, repeats: int, step: Callable | None = None) -> float:
    """Env steps per second of ``step`` (default ``env.step``) over ``actions`` after ``env.reset(seed=0)``,
    from the median of ``repeats`` timed runs."""
    step = env.step if step is None else step

    def run():
        env.reset(seed=0)
        for a in actions:
            step(a)
    return len(actions) / median_time(run, repeats)


def env_speed_args(doc: str) -> argparse.Namespace:
    """Set torch threads and parse the env-speed benchmarks' flags (steps per run, runs, frame size)."""
    from adajepa_mini.settings import set_threads

    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI sets it
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--image-size", type=int, default=64)
    return p.parse_args()


def report(name: str, result: dict, folder: Path = RESULTS) -> dict:
    """Print ``result`` as JSON and write it to ``<folder>/<name>.json`` atomically (default folder:
    ``benchmarks/results``)."""
    result = {"benchmark": name, "machine": {"python": platform.python_version(), "torch": torch.__version__,
                                             "threads": torch.get_num_threads(), "cpu": platform.processor()},
              **result}
    print(json.dumps(result, indent=2))
    atomic_write_json(Path(folder) / f"{name}.json", result)
    return result
