"""Training windows: the frame geometry of one step (``FRAMESKIP`` env steps, ``HISTORY`` frames of context),
proprio from states, and the ``history + 1``-frame windows a world model trains on, gathered in batches
from a dataset's split (:class:`WindowDataset`, :func:`split_windows`). Re-exported by
:mod:`adajepa_mini.data`; imports only :mod:`adajepa_mini.dataset_files`.
"""
from __future__ import annotations

import numpy as np
import torch

from .dataset_files import DatasetError, OfflineDataset, Split

FRAMESKIP = 5
HISTORY = 3


def proprio_from_states(states: np.ndarray) -> np.ndarray:
    """Agent x, y, vx, vy (float32) from 7-D PushObj states; 4-D PointMaze states are that already."""
    states = np.asarray(states)
    if states.shape[-1] == 4:
        return states.astype(np.float32)
    return states[..., [0, 1, 5, 6]].astype(np.float32)



class WindowDataset(torch.utils.data.Dataset):
    """Training windows: ``history`` frames + 1 target frame at stride ``frameskip``.

    Each item has ``pixels`` (history+1, H, W, 3) uint8, ``proprio`` (history+1, 4), ``state``
    (history+1, 7) and ``actions`` (history, 2 * frameskip): the frameskip env actions that follow
    each history frame, concatenated. Proprio and actions are raw env units unless ``normalize``
    (then standardised with the training-split ``stats`` stored in the dataset; the world model
    normally applies those statistics itself, so training uses raw values).
    """

    def __init__(self, split: Split, stats: dict | None = None, history: int = HISTORY,
                 frameskip: int = FRAMESKIP, normalize: bool = False):
        self.split, self.history, self.frameskip = split, history, frameskip
        n, t1 = split.states.shape[:2]
        span = history * frameskip
        starts = np.arange(0, t1 - span)  # frames start .. start + span must exist (t1 = T + 1)
        self.index = np.stack(np.meshgrid(np.arange(n), starts, indexing="ij"), -1).reshape(-1, 2)
        self.offsets = np.arange(history + 1) * frameskip
        self.normalize = normalize
        if normalize:
            if stats is None:
                raise ValueError("normalize=True needs the dataset's stats")
            self.stats = {k: np.asarray(v, np.float32) for k, v in stats.items()}

    def __len__(self) -> int:
        return len(self.index)

    def batch(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        """Vectorised gather of the windows ``idx`` (much faster than a DataLoader on 2 cores)."""
        traj, start = self.index[idx, 0], self.index[idx, 1]
        t = start[:, None] + self.offsets[None]                          # (B, history+1)
        s = self.split
        states = s.states[traj[:, None], t]
        a_t = start[:, None] + np.arange(self.history * self.frameskip)[None]
        actions = s.actions[traj[:, None], a_t].reshape(len(idx), self.history, 2 * self.frameskip)
        proprio = proprio_from_states(states)
        if self.normalize:
            proprio = (proprio - self.stats["proprio_mean"]) / self.stats["proprio_std"]
            actions = (actions - self.stats["action_mean"]) / self.stats["action_std"]
        return {"pixels": torch.from_numpy(np.ascontiguousarray(s.frames[traj[:, None], t])),
                "proprio": torch.from_numpy(proprio.astype(np.float32)),
                "actions": torch.from_numpy(actions.astype(np.float32)),
                "state": torch.from_numpy(states)}

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.batch(np.array([i])).items()}

    def batches(self, batch_size: int, rng: np.random.Generator, shuffle: bool = True):
        """Iterate over the windows in batches (one epoch), shuffled with ``rng``."""
        order = rng.permutation(len(self)) if shuffle else np.arange(len(self))
        for i in range(0, len(order), batch_size):
            yield self.batch(order[i:i + batch_size])


def split_windows(ds: OfflineDataset, split: str, history: int, fix: str) -> WindowDataset:
    """The ``history``-frame windows of a dataset's split; refused (a DatasetError naming the split, its
    trajectories and ``fix``) when it holds none: an empty split, or trajectories shorter than one window."""
    windows = WindowDataset(ds[split], history=history)
    if len(windows) == 0:
        n, t1 = ds[split].states.shape[:2]
        what = "is empty (0 trajectories)" if n == 0 else (
            f"has {n} trajectories of {t1 - 1} steps, shorter than one window of {history} + 1 frames "
            f"({history * FRAMESKIP} steps)")
        raise DatasetError(f"data: the {split} split of {ds.path} {what}; {fix}")
    return windows


def check_dataset_fits(ds: OfflineDataset, image_size: int, who: str) -> None:
    """Refuse a dataset whose frames are not the ``image_size`` px a model (``who``) encodes."""
    if ds.image_size != image_size:
        raise DatasetError(f"data: {ds.path} holds {ds.image_size} px frames but {who} encodes {image_size} px "
                           f"frames; pass --data with a {image_size} px dataset (collect --image-size {image_size}), "
                           "e.g. the one it was trained on")
