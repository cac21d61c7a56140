"""Held-out validation of a training run and the choice of the epoch to keep.

:func:`validate` measures a world model on the test split's windows (teacher-forced loss, its copy-last
baseline, a :data:`ROLLOUT_STEPS`-step open-loop error and the latent spread); :func:`selection_score`
ranks epochs by that error relative to its copy baseline, and :func:`best_record` finds the kept one in a
run's metrics. Used by :mod:`adajepa_mini.train` (which re-exports these names), recipes and cells.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .model import WorldModel
from .objectives import curvature, latent_std
from .windows import WindowDataset

ROLLOUT_STEPS = 5
"""model steps of the open-loop validation rollout (``val_rollout5``)"""
SELECTION_METRICS = {"val_rollout5": "val_rollout5_copy", "val_pred": "val_copy_last"}
"""model selection's metric and its copy baseline, in order of preference: the 5-step open-loop error, else
(test trajectories too short for a 5-step rollout) the teacher-forced one"""


def selection_metric(record: dict) -> str:
    """The first metric of :data:`SELECTION_METRICS` that this validation record holds (not None)."""
    return next(k for k in SELECTION_METRICS if record.get(k) is not None)


def selection_score(record: dict) -> float:
    """Which epoch's weights to keep: the open-loop error (:func:`selection_metric`) relative to its copy
    baseline (scale-free, so epochs with different latent scales compare fairly; lower is better)."""
    key = selection_metric(record)
    return record[key] / max(record[SELECTION_METRICS[key]], 1e-12)


def best_record(metrics: dict) -> dict:
    """The validation record of the epoch whose weights ``model.pt`` holds (``best_epoch``), not the last one."""
    return next(r for r in metrics["epochs"] if r["epoch"] == metrics["best_epoch"])


@torch.no_grad()
def validate(model: WorldModel, windows: WindowDataset, rollouts: WindowDataset, n: int,
             chunk: int = 256) -> dict[str, float]:
    """Teacher-forced loss, copy-last baseline, 5-step open-loop error and latent spread on held-out data.
    Without ``rollouts`` windows (trajectories shorter than the rollout) the open-loop errors are None."""
    model.eval()
    rng = np.random.default_rng(1234)
    idx = rng.choice(len(windows), min(n, len(windows)), replace=False)
    sums = {"pred": 0.0, "copy_last": 0.0, "curvature": 0.0}
    zs = []
    for i in range(0, len(idx), chunk):
        b = windows.batch(idx[i:i + chunk])
        z = model.encode(b["pixels"], b["proprio"])
        a = model.normalize_actions(b["actions"].to(z.device))
        w = len(z) / len(idx)
        sums["pred"] += w * float(model.sequence_loss(z, a))
        sums["copy_last"] += w * float(F.mse_loss(z[:, :-1], z[:, 1:]))
        sums["curvature"] += w * float(curvature(z[..., :model.visual_dim]))
        zs.append(z[:, 0])
    std = latent_std(torch.cat(zs)[:, :model.visual_dim])
    ridx = rng.choice(len(rollouts), min(n, len(rollouts)), replace=False)
    roll, roll_copy = 0.0, 0.0
    for i in range(0, len(ridx), chunk):
        b = rollouts.batch(ridx[i:i + chunk])
        z = model.encode(b["pixels"], b["proprio"])                     # (B, 6, obs_dim)
        a = model.normalize_actions(b["actions"].to(z.device))          # (B, 5, 10)
        pred = model.rollout(z[:, :1], None, a)
        w = len(z) / len(ridx)
        roll += w * float(F.mse_loss(pred[:, 1:], z[:, 1:]))
        roll_copy += w * float(F.mse_loss(z[:, :1].expand_as(z[:, 1:]), z[:, 1:]))
    model.train()
    if len(ridx) == 0:
        roll = roll_copy = None
    return {"val_pred": sums["pred"], "val_copy_last": sums["copy_last"], "val_curvature": sums["curvature"],
            "val_rollout5": roll, "val_rollout5_copy": roll_copy,
            "latent_std_mean": float(std.mean()), "latent_std_min": float(std.min())}
