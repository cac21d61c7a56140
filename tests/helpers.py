"""Shared test helpers: a tiny dataset and an untrained tiny world model with its normalisation."""
from __future__ import annotations

from pathlib import Path

import torch

from adajepa_mini.data import CollectConfig, OfflineDataset, collect, load_dataset
from adajepa_mini.model import WorldModel
from adajepa_mini.train import MODEL_PRESETS


def tiny_world(root: Path, trajectories: int = 20, steps: int = 40, seed: int = 1,
               test_fraction: float = 0.3) -> tuple[OfflineDataset, WorldModel]:
    """Collect a small dataset under ``root/data`` and build an eval-mode tiny model normalised on it."""
    collect(CollectConfig(out=str(root / "data"), trajectories=trajectories, steps=steps, seed=seed,
                          test_fraction=test_fraction), progress=False)
    ds = load_dataset(root / "data")
    torch.manual_seed(0)
    model = WorldModel(MODEL_PRESETS["tiny"]).eval()
    s = ds.stats
    model.set_normalization(s["proprio_mean"], s["proprio_std"], s["action_mean"], s["action_std"])
    return ds, model
