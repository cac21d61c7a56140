"""The options of a training run (``python -m adajepa_mini train``): :class:`TrainConfig`, the lr schedules
and the numeric ranges its :meth:`~TrainConfig.validate` checks before any work. Re-exported by
:mod:`adajepa_mini.train`, which runs it.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .model import model_preset
from .objectives import LOSS_WEIGHTS, MOMENT_ORDERS
from .settings import resolve_device
from .validation import SEED_RANGE, check_choice, check_number, check_unused

LR_SCHEDULES = ("cosine", "constant")
TRAIN_RANGES: dict[str, tuple[float, float, bool]] = {
    "minutes": (0.0, 7 * 24 * 60.0, True), "epochs": (1, 100_000, False), "steps": (1, 10_000_000, False),
    "batch_size": (2, 2048, False), "window": (1, 64, False), "lr_encoder": (0.0, 1.0, True), "lr_predictor": (0.0, 1.0, True),
    "lr_action_proprio": (0.0, 1.0, True), "warmup_steps": (0, 1_000_000, False), "min_lr_ratio": (0.0, 1.0, False),
    "weight_decay": (0.0, 1.0, False), **{name: (0.0, 1000.0, False) for name in LOSS_WEIGHTS},
    "seed": (*SEED_RANGE, False), "val_windows": (1, 100_000, False), "log_every": (1, 1_000_000, False)}
"""(low, high, low end excluded) of each numeric training option (``batch_size`` >= 2: the variance hinge
needs a batch; at most a week of ``minutes``)"""
OPTIONAL_FIELDS = ("minutes", "epochs", "steps", "window")
"""options where None means: not set"""


@dataclass
class TrainConfig:
    """Arguments of ``python -m adajepa_mini train``."""

    data: str
    """dataset directory (from ``collect``)"""
    out: str
    """run directory for model.pt, metrics.json and loss.png"""
    minutes: float | None = None
    """wall-clock budget for the optimisation steps (None: use ``epochs``)"""
    epochs: int | None = None
    """passes over the training windows, counting the whole run (None with minutes and steps None: 1)"""
    steps: int | None = None
    """optimisation steps of the whole run (deterministic length; ``minutes`` then only caps the wall time)"""
    preset: str = "default"
    """model size (see MODEL_PRESETS)"""
    batch_size: int = 64
    """windows per step"""
    window: int | None = None
    """input frames per training window (None: the model's history; a rope model: history + 4, a 3-frame
    history and the planner's 5-step rollout, so it trains on the context its cached rollouts see)"""
    lr_encoder: float = 5e-4
    """Adam lr of the image encoder (paper: 1e-5 at 224 px / GPU scale)"""
    lr_predictor: float = 1e-3
    """AdamW lr of the predictor (paper: 5e-4)"""
    lr_action_proprio: float = 1e-3
    """AdamW lr of the action and proprio encoders (paper: 5e-4)"""
    lr_schedule: str = "cosine"
    """``cosine`` (linear warmup, cosine decay to min_lr_ratio) or ``constant``"""
    warmup_steps: int = 200
    """linear warmup steps of the cosine schedule"""
    min_lr_ratio: float = 0.05
    """final lr as a fraction of the base lr (cosine)"""
    weight_decay: float = 1e-4
    """AdamW weight decay (predictor, action/proprio encoders)"""
    curvature_weight: float = 0.1
    """weight of the temporal-straightening curvature term (paper: 0.1)"""
    variance_weight: float = 1.0
    """weight of the variance hinge that keeps latents from collapsing"""
    covariance_weight: float = 0.0
    """weight of a VICReg-style covariance penalty (decorrelates latent dims)"""
    reconstruction_weight: float = 0.0
    """weight of an auxiliary pixel reconstruction of each window's first frame from its visual latent
    (gradients reach the encoder, so the latent must keep what the image shows, e.g. the block angle)"""
    shape_weight: float = 0.0
    """weight of an auxiliary linear read-out of the block silhouette's pixel moments (centroid and central
    moments of order 2 .. ``shape_order`` of the block-coloured pixels of every frame, standardised) from the
    visual latent"""
    shape_order: int = 3
    """highest moment order of the shape read-out (2, 3 or 4; 4 for shapes with 4-fold symmetry, e.g. +)"""
    seed: int = 0
    """seed for initialisation and batch order"""
    device: str = "cpu"
    """torch device"""
    val_windows: int = 1024
    """validation windows (from the test split)"""
    log_every: int = 25
    """steps between train-loss records"""
    resume: str | None = None
    """checkpoint to continue from (its model config must match ``preset``)"""
    probe: bool = True
    """fit linear probes of the state at the end"""
    overwrite: bool = False
    """replace an existing run directory written by adajepa-mini (only once the new run is complete)"""

    def validate(self) -> "TrainConfig":
        """Check every option before any work (one ValueError naming the option, the value and what is
        allowed), including options that another makes ineffective; returns self."""
        model_preset(self.preset)
        check_choice("lr_schedule", self.lr_schedule, LR_SCHEDULES, kind="lr schedule")
        if self.shape_order not in MOMENT_ORDERS:
            raise ValueError(f"shape_order must be one of {MOMENT_ORDERS}, got {self.shape_order!r}")
        for name, (lo, hi, lo_open) in TRAIN_RANGES.items():
            value = getattr(self, name)
            if value is not None or name not in OPTIONAL_FIELDS:
                check_number(name, value, lo, hi, lo_open=lo_open, integer=isinstance(lo, int))
        resolve_device(self.device)
        if self.epochs is not None and self.steps is not None:
            raise ValueError(f"epochs ({self.epochs}) and steps ({self.steps}) both set the run's length; give one "
                             "(minutes may cap either)")
        if self.shape_weight == 0:
            check_unused(self, ["shape_order"], "with shape_weight 0 (no shape read-out)")
        if self.lr_schedule == "constant":
            check_unused(self, ["warmup_steps", "min_lr_ratio"], "with lr_schedule 'constant'")
        for name in ("data", "out"):
            if not isinstance(getattr(self, name), (str, Path)) or not str(getattr(self, name)).strip():
                raise ValueError(f"{name} must be a directory path, got {getattr(self, name)!r}")
        if self.resume is not None and (not isinstance(self.resume, (str, Path)) or not str(self.resume).strip()):
            raise ValueError(f"resume must be a checkpoint path or None, got {self.resume!r}")
        return self

    def loss_weights(self) -> dict[str, float]:
        """The weights of :func:`adajepa_mini.objectives.jepa_loss`, as its keyword arguments."""
        return {name: getattr(self, name) for name in LOSS_WEIGHTS}
