"""Named end-to-end recipes: collect data, train the world model, train the decoder, in one command.

``python -m adajepa_mini recipe NAME``; ``recipe --help`` lists every recipe in :data:`RECIPES` with its
one-line ``about`` (``quick``: a PushT model in <= 10 minutes on 2 CPU cores; ``pusht`` / ``pushobj``: the
shipped checkpoints; ``*_shape``: the same with the shape-moment read-out). Arguments and every output
are checked before any work (:class:`RecipeRun`).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

from .checkpoint import load_checkpoint, save_checkpoint
from .data import CollectConfig, collect, concat_splits, is_dataset_dir, load_dataset, save_states_split
from .decoder import DECODER_FILE, train_decoder
from .envs import SHAPES, recorded_physics
from .shipped import ShippedBundle, shipped_dir
from .storage import atomic_write_bytes, atomic_write_json, check_writable_output
from .train import TrainConfig, best_record, check_run_output, train
from .validation import SEED_RANGE, check_names, check_number


@dataclass(frozen=True)
class Recipe:
    """One reproducible pipeline."""

    shapes: tuple[str, ...]
    """block shapes of the training data (pushobj; empty for pointmaze)"""
    trajectories: int
    """trajectories to collect (100 steps each)"""
    train_steps: int
    """world-model optimisation steps of batch_size windows (fixes the run: the same seed gives the same model)"""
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
    about: str = ""
    """one line for ``recipe --help``"""
    env: str = "pushobj"
    """environment family of the data (see CollectConfig)"""
    maze: str = "medium"
    """pointmaze: which mazes the data explores (see CollectConfig)"""
    ship_decoder: bool = True
    """ship the decoder beside the checkpoint (pointmaze: no, its 1-minute decoder draws the maze, not the ball)"""
    preset: str = "default"
    """model size and predictor positions (see MODEL_PRESETS; ``rope``: cached rollouts, faster planning)"""
    batch_size: int = 64
    """training windows per step (rope trains on 8-frame windows: 32 of them encode as many frames as 64 of 4)"""

    def collect_config(self, out: str | Path, seed: int) -> CollectConfig:
        """The dataset this recipe collects."""
        where = {"maze": self.maze} if self.env == "pointmaze" else {"shapes": self.shapes}
        return CollectConfig(out=str(out), env=self.env, trajectories=self.trajectories, steps=STEPS, seed=seed,
                             overwrite=True, **where)

    def train_config(self, data: str | Path, run: str | Path, seed: int, device: str = "cpu") -> TrainConfig:
        """The world-model training this recipe runs (it replaces an earlier run of the recipe)."""
        return TrainConfig(data=str(data), out=str(run), steps=self.train_steps, minutes=self.train_minutes,
                           device=device,
                           seed=seed, preset=self.preset, batch_size=self.batch_size,
                           covariance_weight=self.covariance_weight,
                           reconstruction_weight=self.reconstruction_weight, shape_weight=self.shape_weight,
                           shape_order=self.shape_order, overwrite=True)

    def validate(self, name: str = "recipe") -> "Recipe":
        """Check the recipe's settings through the configs it runs (a ValueError naming ``name``)."""
        try:
            self.collect_config("x", 0).validate()
            self.train_config("x", "x", 0).validate()
            if self.unseen_shapes:
                check_names("unseen_shapes", self.unseen_shapes, SHAPES, kind="shape")
            check_number("decoder_minutes", self.decoder_minutes, 0.0, 7 * 24 * 60.0, lo_open=True)
        except ValueError as e:
            raise ValueError(f"recipe {name!r}: {e}") from e
        return self


STEPS = 100
"""env steps per collected trajectory"""
RECIPES: dict[str, Recipe] = {
    "quick": Recipe(shapes=("T",), trajectories=1000, train_steps=1800, train_minutes=8.0, decoder_minutes=1.0,
                    reconstruction_weight=1.0, about="a PushT (T, 64 px) model in <= 10 minutes on 2 CPU cores"),
    "pusht": Recipe(shapes=("T",), trajectories=1000, train_steps=5000, train_minutes=85.0, decoder_minutes=5.0,
                    reconstruction_weight=1.0, preset="rope", batch_size=32, ship_as="pusht",
                    about="the shipped default PushT checkpoint, rope predictor (about 40 minutes)"),
    "pushobj": Recipe(shapes=("T", "L", "Z", "+"), trajectories=2000, train_steps=5000, train_minutes=85.0,
                      decoder_minutes=5.0, reconstruction_weight=1.0, preset="rope", batch_size=32, ship_as="pushobj",
                      unseen_shapes=("I", "smallT", "square"),
                      about="the shipped PushObj (T, L, Z, +) checkpoint, rope predictor, with goals of unseen shapes "
                            "(about 45 minutes)"),
    "pointmaze": Recipe(shapes=(), env="pointmaze", maze="medium", trajectories=1000, train_steps=1200,
                        train_minutes=12.0, decoder_minutes=1.0, reconstruction_weight=1.0, ship_as="pointmaze",
                        ship_decoder=False,
                        about="the shipped PointMaze medium-maze model (1,000 x 100 random-force steps) in <= 15 "
                              "minutes on one CPU thread"),
    "pointmaze_diverse": Recipe(shapes=(), env="pointmaze", maze="diverse", trajectories=2000, train_steps=2400,
                                train_minutes=45.0, decoder_minutes=1.0, reconstruction_weight=1.0,
                                ship_as="pointmaze_diverse", ship_decoder=False,
                                about="the shipped PointMaze model of the 25 training layouts (2,000 x 100 "
                                      "random-force steps, 80 per layout) in <= 30 minutes on one idle CPU thread"),
}
RECIPES["pointmaze_medium"] = RECIPES["pointmaze"]  # the name; "pointmaze" stays (public API)
# the same data and training frames with the rope predictor (a cached rollout: ~2x faster CEM replans)
RECIPES["pointmaze_rope"] = replace(RECIPES["pointmaze"], preset="rope", batch_size=32, train_minutes=30.0,
                                    ship_as="pointmaze_rope",
                                    about="pointmaze with the rope predictor (cached rollouts: about 2x faster "
                                          "CEM) in <= 15 minutes on one CPU thread")
RECIPES["pusht_rope"], RECIPES["pushobj_rope"] = RECIPES["pusht"], RECIPES["pushobj"]  # their names before promotion
# the paper's predictor (learned absolute positions, batch 64 windows of 4 frames) on the same data: the
# predictor of the previous shipped checkpoints (results/v1/ at commit 050321c, which were also trained with pusher-block friction 1)
RECIPES["pusht_absolute"] = replace(RECIPES["pusht"], preset="default", batch_size=64, ship_as=None,
                                    about="pusht with the paper's predictor (absolute positions; not shipped)")
RECIPES["pushobj_absolute"] = replace(RECIPES["pushobj"], preset="default", batch_size=64, ship_as=None,
                                      about="pushobj with the paper's predictor (absolute positions; not shipped)")
# the same with the shape-moment read-out: latents that carry the block angle (probe R^2 >= 0.8)
RECIPES["pusht_shape"] = replace(RECIPES["pusht"], shape_weight=0.3, ship_as="pusht_shape",
                                 about="pusht + the shape-moment read-out (latents that carry the block angle)")
RECIPES["pushobj_shape"] = replace(RECIPES["pushobj"], shape_weight=0.3, shape_order=4, ship_as="pushobj_shape",
                                   about="pushobj + the shape-moment read-out (4th-order moments for the +)")


def get_recipe(name: str) -> Recipe:
    if not isinstance(name, str) or name not in RECIPES:
        raise ValueError(f"name: unknown recipe {name!r}; valid recipes: {', '.join(RECIPES)}")
    return RECIPES[name]


@dataclass
class RecipeRun:
    """Arguments of ``python -m adajepa_mini recipe``."""

    name: str
    """which recipe (see RECIPES)"""
    root: str = "."
    """where data/<name> and runs/<name> go"""
    seed: int = 0
    """seed of the data (the unseen-shape goals use seed + 1) and of training"""
    ship: bool = False
    """copy the result into adajepa_mini/checkpoints/ (shipped recipes only)"""
    device: str = "cpu"
    """torch device of training and the decoder ('cpu', 'cuda', 'cuda:N'; the shipped checkpoints are CPU runs)"""

    def validate(self) -> "RecipeRun":
        """Check the arguments and the outputs before any work: every output of the recipe is either absent
        or one it may replace (a dataset, a run); returns self."""
        r = get_recipe(self.name).validate(self.name)
        check_number("seed", self.seed, SEED_RANGE[0], SEED_RANGE[1] - 1, integer=True)
        if self.ship and r.ship_as is None:
            raise ValueError(f"ship: recipe {self.name!r} is not shipped; shipped recipes: "
                             + ", ".join(k for k, v in RECIPES.items() if v.ship_as))
        data, run = self.paths()
        check_writable_output(data, "directory", True, is_ours=is_dataset_dir, what="dataset", option="root")
        if r.unseen_shapes:
            check_writable_output(unseen_dir(self.name, self.root), "directory", True, is_ours=is_dataset_dir,
                                  what="dataset", option="root")
        check_run_output(r.train_config(data, run, self.seed, self.device).validate())  # the rules train itself applies
        return self

    def paths(self) -> tuple[Path, Path]:
        """(data/<name>, runs/<name>) under the root."""
        return Path(self.root) / "data" / self.name, Path(self.root) / "runs" / self.name


def unseen_dir(name: str, root: str | Path = ".") -> Path:
    """Where a recipe's unseen-shape goal trajectories go."""
    return Path(root) / "data" / f"{name}_unseen"


def run_recipe(run: RecipeRun | str, progress: bool = True, **options) -> dict:
    """Run a recipe under ``root`` (data/<name>, runs/<name>); optionally copy the result into the package.

    ``run`` is a :class:`RecipeRun`, or a recipe name with the other fields as ``options``
    (``run_recipe("quick", root="tmp")``). Arguments and outputs are checked before any work.
    """
    run = run if isinstance(run, RecipeRun) else RecipeRun(name=run, **options)
    run.validate()
    name, root, seed, ship = run.name, run.root, run.seed, run.ship
    r = get_recipe(name)
    t0 = time.perf_counter()
    data, run_dir = run.paths()
    want = r.collect_config(data, seed)
    try:  # reuse data/<name> only if it is exactly what this recipe collects (train verifies it next)
        have = json.loads((data / "meta.json").read_text())["config"] if is_dataset_dir(data) else {}
        keys = ("env", "shapes", "trajectories", "steps", "seed") + (("maze",) if want.env == "pointmaze" else ())
        reuse = all(have[k] == (list(v) if isinstance(v, tuple) else v)
                    for k, v in ((k, getattr(want, k)) for k in keys))
        if want.env == "pushobj":  # data collected before the physics options has friction 1: not reused
            reuse = reuse and recorded_physics(have) == want.physics()
    except (KeyError, ValueError):
        reuse = False
    if not reuse:
        collect(want, progress=progress)
    if r.unseen_shapes:
        collect_unseen(name, root, seed, progress)
    metrics = train(r.train_config(data, run_dir, seed, run.device), progress=progress)
    dec = train_decoder(str(run_dir / "model.pt"), data=str(data), epochs=100, minutes=r.decoder_minutes, seed=seed,
                        overwrite=True, device=run.device, progress=progress)
    summary = {"recipe": name, "command": f"python -m adajepa_mini recipe {name}" + (" --ship" if ship else "")
               + (f" --device {run.device}" if run.device != "cpu" else ""),
               "minutes_total": round((time.perf_counter() - t0) / 60, 2), "steps": metrics["steps"],
               "stopped_by": metrics["stopped_by"], "best_step": metrics["best_step"],
               "best": best_record(metrics),
               "final": metrics["epochs"][-1], "probe_r2": metrics.get("probe_r2"), "decoder": dec}
    if "probe_r2_by_shape" in metrics:
        summary["probe_r2_by_shape"] = metrics["probe_r2_by_shape"]
    atomic_write_json(run_dir / "recipe.json", summary)
    if ship:
        ship_run(name, root)
    return summary


def collect_unseen(name: str, root: str = ".", seed: int = 0, progress: bool = True) -> Path:
    """Goal trajectories of the recipe's unseen shapes under ``data/<name>_unseen`` (another seed)."""
    r = get_recipe(name)
    return collect(CollectConfig(out=str(unseen_dir(name, root)), shapes=r.unseen_shapes,
                                 trajectories=r.unseen_trajectories * len(r.unseen_shapes), steps=STEPS,
                                 seed=seed + 1, test_fraction=0.5, overwrite=True), progress=progress)


def ship_run(name: str, root: str = ".") -> Path:
    """Copy a finished recipe run into adajepa_mini/checkpoints/: weights without optimizer state,
    the decoder (unless the recipe ships none), the states-only test split (for goals; PushObj only, PointMaze
    goals come from the goal generators) and the recipe summary."""
    r = get_recipe(name)
    if r.ship_as is None:
        raise ValueError(f"recipe {name!r} is not shipped; shipped recipes: "
                         + ", ".join(k for k, v in RECIPES.items() if v.ship_as))
    data, run = RecipeRun(name, root).paths()
    bundle = ShippedBundle(r.ship_as)
    shipped_dir().mkdir(exist_ok=True)
    model, payload = load_checkpoint(run / "model.pt")
    keep = {k: v for k, v in payload.items() if k not in ("format", "version", "model_config", "state_dict", "optimizer")}
    save_checkpoint(bundle.checkpoint, model, **keep)
    if r.ship_decoder:
        atomic_write_bytes(bundle.decoder, (run / DECODER_FILE).read_bytes())
    else:  # a decoder shipped earlier would no longer match these weights
        bundle.decoder.unlink(missing_ok=True)
    if r.env == "pushobj":
        ds = load_dataset(data, mmap=True)
        test, meta = ds["test"], {**ds.meta["config"]}
        if r.unseen_shapes:  # goals of the shapes never trained on, for the shape-shift evaluation
            unseen = load_dataset(unseen_dir(name, root), mmap=True)
            test, meta["unseen"] = concat_splits([test, unseen["test"]]), unseen.meta["config"]
        save_states_split(test, bundle.goals, meta=meta)
    atomic_write_bytes(bundle.summary, (run / "recipe.json").read_bytes())
    return bundle.checkpoint
