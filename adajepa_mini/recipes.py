"""Named end-to-end recipes: collect data, train the world model, train the decoder, in one command.

``python -m adajepa_mini recipe quick``  -> a PushT (T, 64 px) model in <= 10 minutes on 2 CPU cores.
``python -m adajepa_mini recipe pusht``  -> the shipped default PushT checkpoint (<= 90 minutes).
``python -m adajepa_mini recipe pushobj`` -> the shipped PushObj (T, L, Z, +) checkpoint (<= 90 minutes).
``recipe pusht_shape`` / ``recipe pushobj_shape``: the same + the shape-moment read-out (angle-carrying latents).
"""
from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

from .checkpoint import load_checkpoint, save_checkpoint
from .data import CollectConfig, collect, concat_splits, load_dataset, save_states_split
from .decoder import DECODER_FILE, train_decoder
from .shipped import ShippedBundle, shipped_dir
from .train import TrainConfig, train


@dataclass(frozen=True)
class Recipe:
    """One reproducible pipeline."""

    shapes: tuple[str, ...]
    """block shapes of the training data"""
    trajectories: int
    """trajectories to collect (100 steps each)"""
    train_steps: int
    """world-model optimisation steps (batch 64; fixes the run, so the same seed gives the same model)"""
    train_minutes: float
    """wall-clock cap on training (reached only on a machine slower than the recipe assumes)"""
    decoder_minutes: float
    """wall-clock budget of decoder training"""
    unseen_shapes: tuple[str, ...] = ()
    """shapes never trained on whose held-out goals ship beside the checkpoint (shape-shift evaluation)"""
    unseen_trajectories: int = 60
    """trajectories collected per unseen shape (half held out as goals, like a test split)"""
    covariance_weight: float = 0.0
    """weight of the covariance penalty (see TrainConfig)"""
    reconstruction_weight: float = 0.0
    """weight of the auxiliary pixel reconstruction (see TrainConfig)"""
    shape_weight: float = 0.0
    """weight of the auxiliary block-silhouette moment read-out (see TrainConfig)"""
    shape_order: int = 3
    """highest moment order of that read-out (see TrainConfig)"""
    ship_as: str | None = None
    """file stem under adajepa_mini/checkpoints/ when the result is shipped"""


RECIPES: dict[str, Recipe] = {
    "quick": Recipe(shapes=("T",), trajectories=1000, train_steps=1800, train_minutes=8.0, decoder_minutes=1.0,
                    reconstruction_weight=1.0),
    "pusht": Recipe(shapes=("T",), trajectories=1000, train_steps=5000, train_minutes=85.0, decoder_minutes=5.0,
                    reconstruction_weight=1.0, ship_as="pusht"),
    "pushobj": Recipe(shapes=("T", "L", "Z", "+"), trajectories=2000, train_steps=5000, train_minutes=85.0,
                      decoder_minutes=5.0, reconstruction_weight=1.0, ship_as="pushobj",
                      unseen_shapes=("I", "smallT", "square")),
}
# the same with the shape-moment read-out: latents that carry the block angle (probe R^2 >= 0.8)
RECIPES["pusht_shape"] = replace(RECIPES["pusht"], shape_weight=0.3, ship_as="pusht_shape")
RECIPES["pushobj_shape"] = replace(RECIPES["pushobj"], shape_weight=0.3, shape_order=4, ship_as="pushobj_shape")


def get_recipe(name: str) -> Recipe:
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; valid recipes: {', '.join(RECIPES)}")
    return RECIPES[name]


def run_recipe(name: str, root: str = ".", seed: int = 0, ship: bool = False, progress: bool = True) -> dict:
    """Run a recipe under ``root`` (data/<name>, runs/<name>); optionally copy the result into the package."""
    r = get_recipe(name)
    t0 = time.perf_counter()
    data, run = Path(root) / "data" / name, Path(root) / "runs" / name
    want = CollectConfig(out=str(data), shapes=r.shapes, trajectories=r.trajectories, steps=100, seed=seed,
                         overwrite=True)
    try:  # reuse data/<name> only if it is exactly what this recipe collects
        have = load_dataset(data, mmap=True).meta["config"]
        reuse = all(have[k] == v for k, v in (("shapes", list(r.shapes)), ("trajectories", r.trajectories),
                                               ("steps", 100), ("seed", seed)))
    except ValueError:
        reuse = False
    if not reuse:
        collect(want, progress=progress)
    if r.unseen_shapes:
        collect_unseen(name, root, seed, progress)
    metrics = train(TrainConfig(data=str(data), out=str(run), steps=r.train_steps, minutes=r.train_minutes, seed=seed,
                                covariance_weight=r.covariance_weight,
                                reconstruction_weight=r.reconstruction_weight, shape_weight=r.shape_weight,
                                shape_order=r.shape_order),
                   progress=progress)
    dec = train_decoder(str(run / "model.pt"), data=str(data), epochs=100, minutes=r.decoder_minutes, seed=seed,
                        progress=progress)
    summary = {"recipe": name, "command": f"python -m adajepa_mini recipe {name}" + (" --ship" if ship else ""),
               "minutes_total": round((time.perf_counter() - t0) / 60, 2), "steps": metrics["steps"],
               "stopped_by": metrics["stopped_by"], "best_step": metrics["best_step"],
               "best": next(r for r in metrics["epochs"] if r["step"] == metrics["best_step"]),
               "final": metrics["epochs"][-1], "probe_r2": metrics.get("probe_r2"), "decoder": dec}
    if "probe_r2_by_shape" in metrics:
        summary["probe_r2_by_shape"] = metrics["probe_r2_by_shape"]
    (run / "recipe.json").write_text(json.dumps(summary, indent=2))
    if ship:
        ship_run(name, root)
    return summary


def collect_unseen(name: str, root: str = ".", seed: int = 0, progress: bool = True) -> Path:
    """Goal trajectories of the recipe's unseen shapes under ``data/<name>_unseen`` (another seed)."""
    r = get_recipe(name)
    return collect(CollectConfig(out=str(Path(root) / "data" / f"{name}_unseen"), shapes=r.unseen_shapes,
                                 trajectories=r.unseen_trajectories * len(r.unseen_shapes), steps=100,
                                 seed=seed + 1, test_fraction=0.5, overwrite=True), progress=progress)


def ship_run(name: str, root: str = ".") -> Path:
    """Copy a finished recipe run into adajepa_mini/checkpoints/: weights without optimizer state,
    the decoder, the states-only test split (for goals) and the recipe summary."""
    r = get_recipe(name)
    if r.ship_as is None:
        raise ValueError(f"recipe {name!r} is not shipped; shipped recipes: "
                         + ", ".join(k for k, v in RECIPES.items() if v.ship_as))
    data, run = Path(root) / "data" / name, Path(root) / "runs" / name
    bundle = ShippedBundle(r.ship_as)
    shipped_dir().mkdir(exist_ok=True)
    model, payload = load_checkpoint(run / "model.pt")
    keep = {k: v for k, v in payload.items() if k not in ("format", "version", "model_config", "state_dict", "optimizer")}
    save_checkpoint(bundle.checkpoint, model, **keep)
    shutil.copyfile(run / DECODER_FILE, bundle.decoder)
    ds = load_dataset(data, mmap=True)
    test, meta = ds["test"], {**ds.meta["config"]}
    if r.unseen_shapes:  # goals of the shapes never trained on, for the shape-shift evaluation
        unseen = load_dataset(Path(root) / "data" / f"{name}_unseen", mmap=True)
        test, meta["unseen"] = concat_splits([test, unseen["test"]]), unseen.meta["config"]
    save_states_split(test, bundle.goals, meta=meta)
    shutil.copyfile(run / "recipe.json", bundle.summary)
    return bundle.checkpoint
