"""Shared test set-up: torch threads as the CLI sets them, and a tiny dataset with an untrained tiny
world model normalised on it (``tiny_world``)."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import pytest
import torch

from adajepa_mini import settings
from adajepa_mini.data import CollectConfig, OfflineDataset, collect, load_dataset
from adajepa_mini.model import MODEL_PRESETS, WorldModel


def pytest_configure(config: pytest.Config) -> None:
    settings.set_threads()  # $ADAJEPA_THREADS or 1: the suite is an entry point like the CLI


def make_tiny_world(root: Path, trajectories: int = 20, steps: int = 40, seed: int = 1,
                    test_fraction: float = 0.3, **collect_options) -> tuple[OfflineDataset, WorldModel]:
    """Collect a small dataset under ``root/data`` and build an eval-mode tiny model normalised on it."""
    collect(CollectConfig(out=str(root / "data"), trajectories=trajectories, steps=steps, seed=seed,
                          test_fraction=test_fraction, **collect_options), progress=False)
    ds = load_dataset(root / "data")
    torch.manual_seed(0)
    model = WorldModel(MODEL_PRESETS["tiny"]).eval()
    s = ds.stats
    model.set_normalization(s["proprio_mean"], s["proprio_std"], s["action_mean"], s["action_std"])
    return ds, model


@pytest.fixture(scope="session")
def tiny_world() -> Callable[..., tuple[OfflineDataset, WorldModel]]:
    """``tiny_world(root, trajectories=20, steps=40, seed=1, test_fraction=0.3) -> (dataset, model)``:
    a small dataset under ``root/data`` and an untrained eval-mode tiny model normalised on it."""
    return make_tiny_world


@pytest.fixture(scope="session")
def tiny_maze_world() -> Callable[..., tuple[OfflineDataset, WorldModel]]:
    """``tiny_maze_world(root, trajectories=12, steps=30, seed=1) -> (dataset, model)``: the PointMaze
    equivalent of ``tiny_world`` (a small medium-maze dataset, an untrained tiny model normalised on it)."""
    def make(root: Path, trajectories: int = 12, steps: int = 30, seed: int = 1):
        return make_tiny_world(root, trajectories, steps, seed, env="pointmaze", maze="medium")
    return make
