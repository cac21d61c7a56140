"""Named end-to-end recipes: collect data, train the world model, train the decoder, in one command.

``python -m adajepa_mini recipe quick``  -> a PushT (T, 64 px) model in <= 10 minutes on 2 CPU cores.
``python -m adajepa_mini recipe pusht``  -> the shipped default PushT checkpoint (<= 90 minutes).
``python -m adajepa_mini recipe pushobj`` -> the shipped PushObj (T, L, Z, +) checkpoint (<= 90 minutes).
"""
from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from .data import CollectConfig, collect, load_dataset
from .train import TrainConfig, train, train_decoder

SHIPPED = Path(__file__).resolve().parent / "checkpoints"


@dataclass(frozen=True)
class Recipe:
    """One reproducible pipeline."""

    shapes: tuple[str, ...]
    """block shapes of the training data"""
    trajectories: int
    """trajectories to collect (100 steps each)"""
    train_minutes: float
    """wall-clock budget of world-model training"""
    decoder_minutes: float
    """wall-clock budget of decoder training"""
    ship_as: str | None = None
    """file stem under adajepa_mini/checkpoints/ when the result is shipped"""


RECIPES: dict[str, Recipe] = {
    "quick": Recipe(shapes=("T",), trajectories=1000, train_minutes=8.0, decoder_minutes=1.0),
    "pusht": Recipe(shapes=("T",), trajectories=2000, train_minutes=80.0, decoder_minutes=5.0, ship_as="pusht"),
    "pushobj": Recipe(shapes=("T", "L", "Z", "+"), trajectories=2000, train_minutes=80.0, decoder_minutes=5.0,
                      ship_as="pushobj"),
}


def get_recipe(name: str) -> Recipe:
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; valid recipes: {', '.join(RECIPES)}")
    return RECIPES[name]


def run_recipe(name: str, root: str = ".", seed: int = 0, ship: bool = False, progress: bool = True) -> dict:
    """Run a recipe under ``root`` (data/<name>, runs/<name>); optionally copy the result into the package."""
    r = get_recipe(name)
    t0 = time.perf_counter()
    data, run = Path(root) / "data" / name, Path(root) / "runs" / name
    try:
        load_dataset(data, mmap=True)
    except ValueError:
        collect(CollectConfig(out=str(data), shapes=r.shapes, trajectories=r.trajectories, steps=100, seed=seed,
                              overwrite=data.exists()), progress=progress)
    metrics = train(TrainConfig(data=str(data), out=str(run), minutes=r.train_minutes, seed=seed), progress=progress)
    dec = train_decoder(str(run / "model.pt"), data=str(data), epochs=100, minutes=r.decoder_minutes, seed=seed,
                        progress=progress)
    summary = {"recipe": name, "command": f"python -m adajepa_mini recipe {name}" + (" --ship" if ship else ""),
               "minutes_total": round((time.perf_counter() - t0) / 60, 2), "steps": metrics["steps"],
               "final": metrics["epochs"][-1], "probe_r2": metrics.get("probe_r2"), "decoder": dec}
    (run / "recipe.json").write_text(json.dumps(summary, indent=2))
    if ship and r.ship_as:
        SHIPPED.mkdir(exist_ok=True)
        shutil.copyfile(run / "model.pt", SHIPPED / f"{r.ship_as}.pt")
        shutil.copyfile(run / "decoder.pt", SHIPPED / f"{r.ship_as}_decoder.pt")
        (SHIPPED / f"{r.ship_as}.json").write_text(json.dumps(summary, indent=2))
    return summary
