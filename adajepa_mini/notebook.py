"""Set-up helpers the teaching notebooks (``notebooks/``) share.

:func:`setup` (torch threads, as the CLI sets them), :func:`notebook_root` (where notebooks write),
:func:`notebook_model` (the checkpoint a notebook should use: shipped, recipe-trained or a tiny
quick-mode model, cached), :func:`notebook_cem` and :func:`notebook_problems` (planner sizes and
start/goal problems per mode) and :func:`result_tables` (precomputed tables under ``results/``).
Figures are in :mod:`adajepa_mini.figures`, episode inspection in :mod:`adajepa_mini.inspection`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import settings
from .decoder import DECODER_FILE
from .shipped import DEFAULT_NAME, ShippedBundle

def find_repo() -> Path:
    """The checkout the notebooks run in (``runs/`` and ``results/`` live there): ``$ADAJEPA_REPO`` if set;
    else the source tree this package lies in (a checkout or an editable install: the folder above the
    package, holding ``pyproject.toml``); else, for an installed package (site-packages), the current
    directory, which is where a notebook runs."""
    env = os.environ.get("ADAJEPA_REPO")
    if env:
        return Path(env).expanduser().resolve()
    source = Path(__file__).resolve().parents[1]
    if (source / "pyproject.toml").is_file() and (source / "adajepa_mini").is_dir():
        return source
    return Path.cwd().resolve()


REPO = find_repo()
"""the checkout the notebooks run in (:func:`find_repo`, read at import)"""


def setup() -> int:
    """Call once at the top of a notebook: torch's thread count from ``$ADAJEPA_THREADS`` (default 1), as
    the CLI sets it. Returns the thread count."""
    return settings.set_threads()


def notebook_root() -> Path:
    """Where notebooks write data and runs: ``$ADAJEPA_NB_ROOT`` or ``<repo>/runs/notebooks``."""
    env = os.environ.get("ADAJEPA_NB_ROOT")
    root = Path(env) if env else REPO / "runs" / "notebooks"
    root.mkdir(parents=True, exist_ok=True)
    return root


@dataclass
class NotebookModel:
    """A world model for a notebook: checkpoint, decoder and the goal source (data dir or test npz)."""

    checkpoint: str
    decoder: str | None
    """None for PointMaze (no decoder ships)"""
    data: str | None
    """None for PointMaze (its goals come from the goal generators)"""
    source: str
    """how it was obtained: shipped, recipe quick (trained or reused), or quick-mode tiny"""
    env: str = "pushobj"
    """the env family the model was trained on (pushobj or pointmaze)"""


def result_tables(pattern: str) -> list[Path]:
    """Markdown tables under the repository's ``results/`` matching ``pattern`` (sorted; [] if none, as from an
    installed package run outside a checkout: the results are not in the wheel)."""
    return sorted((REPO / "results").glob(pattern))


def notebook_cem(quick: bool):
    """The notebooks' CEM settings: the official 200 / 30 / 10, or a tiny 16 / 4 / 2 in quick mode."""
    from .planning import CEMConfig
    return CEMConfig(samples=16, topk=4, iterations=2) if quick else CEMConfig()


def notebook_problems(nm: "NotebookModel", episodes: int, seed: int = 0, **eval_kw: Any) -> list:
    """The start/goal problems a notebook runs (drawn from the notebook model's goal data; for PointMaze
    from the goal generators, with ``maze`` / ``mass_scale`` / ``damping_scale`` in ``eval_kw``)."""
    from .evaluation import EvalConfig, make_problems
    cfg = EvalConfig(checkpoint=nm.checkpoint, data=nm.data, env=nm.env, episodes=episodes, seeds=(seed,), **eval_kw)
    return make_problems(cfg.validate(), nm.data)


def notebook_model(quick: bool, name: str = DEFAULT_NAME, progress: bool = True) -> NotebookModel:
    """The model a notebook uses (reused when already there).

    quick: a tiny model (preset "tiny", 24 trajectories, 1 epoch) under the notebook root.
    full: the shipped ``adajepa_mini/checkpoints/<name>.pt`` if it exists, else the quick recipe
    (``python -m adajepa_mini recipe quick``, <= 10 min) under the notebook root.
    ``name="pointmaze"`` / ``"pointmaze_diverse"``: the same on the medium maze / the 25 training layouts
    (no decoder; full mode falls back to ``recipe pointmaze``, about 12 min, / ``recipe pointmaze_diverse``,
    about 40 min).
    """
    from .data import CollectConfig, collect
    from .decoder import train_decoder
    from .recipes import RECIPES, run_recipe
    from .train import TrainConfig, train

    root = notebook_root()
    if name in RECIPES and RECIPES[name].env == "pointmaze":
        return _pointmaze_model(name, quick, root, progress)
    if quick:
        data, run = root / "data" / "nb-quick", root / "runs" / "nb-quick"
        if not (run / DECODER_FILE).exists():
            collect(CollectConfig(out=str(data), shapes=("T",), trajectories=24, test_fraction=0.2, seed=0,
                                  overwrite=True), progress=progress)
            train(TrainConfig(data=str(data), out=str(run), epochs=1, preset="tiny", val_windows=128,
                              probe=False, overwrite=True), progress=progress)
            train_decoder(str(run / "model.pt"), data=str(data), epochs=1, progress=progress)
        return NotebookModel(str(run / "model.pt"), str(run / DECODER_FILE), str(data), "quick-mode tiny model")
    shipped = ShippedBundle(name)
    if shipped.exists():
        return NotebookModel(str(shipped.checkpoint), str(shipped.decoder), str(shipped.goals),
                             f"shipped checkpoint {shipped.checkpoint.name}")
    run = root / "runs" / "quick"
    if not (run / DECODER_FILE).exists():
        run_recipe("quick", root=str(root), progress=progress)
        return NotebookModel(str(run / "model.pt"), str(run / DECODER_FILE), str(root / "data" / "quick"),
                             "recipe quick (trained now)")
    return NotebookModel(str(run / "model.pt"), str(run / DECODER_FILE), str(root / "data" / "quick"),
                         "recipe quick (reused)")


def _pointmaze_model(name: str, quick: bool, root: Path, progress: bool) -> NotebookModel:
    """:func:`notebook_model` for the PointMaze recipe ``name``: a tiny model of the recipe's mazes (24
    trajectories, 10 steps of 32: seconds), the model it ships, or the recipe run now."""
    from .data import CollectConfig, collect
    from .recipes import RECIPES, run_recipe
    from .train import TrainConfig, train

    if quick:
        data, run = root / "data" / f"nb-quick-{name}", root / "runs" / f"nb-quick-{name}"
        if not (run / "model.pt").exists():
            collect(CollectConfig(out=str(data), env="pointmaze", maze=RECIPES[name].maze, trajectories=24,
                                  test_fraction=0.2, seed=0, overwrite=True), progress=progress)
            train(TrainConfig(data=str(data), out=str(run), steps=10, batch_size=32, preset="tiny", val_windows=64,
                              probe=False, overwrite=True), progress=progress)
        return NotebookModel(str(run / "model.pt"), None, None, "quick-mode tiny model", "pointmaze")
    shipped = ShippedBundle(RECIPES[name].ship_as or name)
    if shipped.exists():
        return NotebookModel(str(shipped.checkpoint), None, None, f"shipped checkpoint {shipped.checkpoint.name}",
                             "pointmaze")
    run = root / "runs" / name
    how = "reused" if (run / "model.pt").exists() else "trained now"
    if how == "trained now":
        run_recipe(name, root=str(root), progress=progress)
    return NotebookModel(str(run / "model.pt"), None, None, f"recipe {name} ({how})", "pointmaze")
