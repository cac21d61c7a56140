"""Training the JEPA world model: the config, the optimiser and its lr schedule, validation, the loop.

``python -m adajepa_mini train --data DIR --out RUN --minutes M`` writes to RUN: ``model.pt`` (the
checkpoint of the best validation epoch), ``last.pt`` (for ``--resume``), ``metrics.json`` (per-epoch
validation, probes, throughput) and ``loss.png``. The loss is :func:`adajepa_mini.objectives.jepa_loss`;
the visualisation decoder is trained afterwards (:mod:`adajepa_mini.decoder`).
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from .checkpoint import FORMAT as CHECKPOINT_FORMAT
from .checkpoint import (CheckpointError, config_mismatch, load_checkpoint, read_checkpoint, save_checkpoint,
                         torch_file_format)
from .data import FRAMESKIP, OfflineDataset, WindowDataset, load_dataset, split_windows
from .decoder import init_decoder_bias
from .memory import check_memory
from .model import Decoder, ModelConfig, WorldModel, model_preset, parameter_groups
from .objectives import LOSS_WEIGHTS, MOMENT_ORDERS, ShapeHead, curvature, jepa_loss, latent_std
from .probe import linear_probe, shape_probe
from .reports import save_loss_plot
from .settings import resolve_device
from .storage import atomic_directory, atomic_write_json, check_writable_output
from .validation import SEED_RANGE, check_choice, check_number, check_unused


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


ROLLOUT_STEPS = 5
"""model steps of the open-loop validation rollout (``val_rollout5``)"""
ACTIVATION_BYTES = 24
"""bytes a training step keeps per encoder activation element (the float input and every block's output,
with the copies the backward pass saves): measured 18-24 on the default and tiny presets at 64 and 128 px"""


def step_peak_bytes(mcfg: ModelConfig, batch_size: int, frames: int) -> float:
    """Memory of one training step's encoder activations: ``batch_size`` windows of ``frames`` frames, each the
    float input plus every residual block's output map, at :data:`ACTIVATION_BYTES` per element."""
    side, elements = mcfg.image_size, 3 * mcfg.image_size ** 2
    for channels, stride in zip(mcfg.channels, mcfg.strides):
        side = max(1, side // stride)
        elements += channels * side * side
    return float(batch_size) * frames * elements * ACTIVATION_BYTES


ROPE_EXTRA_FRAMES = 4
"""a rope model's default training window is history + this (the planner's 5-step rollout past the history)"""


def training_window(cfg: TrainConfig, mcfg: ModelConfig) -> int:
    """Input frames per training window: ``cfg.window``, or the model's history (+ ROPE_EXTRA_FRAMES for rope)."""
    if cfg.window is not None:
        return cfg.window
    return mcfg.history + (ROPE_EXTRA_FRAMES if mcfg.positions == "rope" else 0)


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


def lr_factor(cfg: TrainConfig, step: int, progress: float, warmup: int | None = None) -> float:
    """Multiplier of every base lr at ``step``; ``progress`` in [0, 1] is the fraction of the run done;
    ``warmup`` overrides ``cfg.warmup_steps`` (short runs warm up for a tenth of their steps)."""
    if cfg.lr_schedule == "constant":
        return 1.0
    warm = min(1.0, (step + 1) / max(1, cfg.warmup_steps if warmup is None else warmup))
    cos = 0.5 * (1 + math.cos(math.pi * min(1.0, max(0.0, progress))))
    return warm * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * cos)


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


def make_optimizer(model: WorldModel, cfg: TrainConfig, aux: Decoder | None = None,
                   shape: ShapeHead | None = None) -> torch.optim.Optimizer:
    """AdamW over the encoder, predictor and action/proprio groups at their lrs (weight decay on the last
    two), plus the auxiliary reconstruction decoder and shape head at the predictor lr without decay."""
    g = parameter_groups(model)
    extra = [{"params": list(m.parameters()), "lr": cfg.lr_predictor, "weight_decay": 0.0, "name": name}
             for name, m in (("aux_decoder", aux), ("aux_shape", shape)) if m is not None]
    return torch.optim.AdamW(extra + [
        {"params": g["encoder"], "lr": cfg.lr_encoder, "weight_decay": 0.0, "name": "encoder"},
        {"params": g["predictor"], "lr": cfg.lr_predictor, "weight_decay": cfg.weight_decay, "name": "predictor"},
        {"params": g["action_proprio"], "lr": cfg.lr_action_proprio, "weight_decay": cfg.weight_decay,
         "name": "action_proprio"},
    ])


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


RUN_CHECKPOINTS = ("model.pt", "last.pt")
"""the checkpoints that mark a directory as a training run (see :func:`is_run_dir`)"""


def is_run_dir(path: str | Path) -> bool:
    """A run directory that ``train`` wrote: it holds an adajepa-mini checkpoint as model.pt or last.pt."""
    path = Path(path)
    return path.is_dir() and any(torch_file_format(path / name) == CHECKPOINT_FORMAT for name in RUN_CHECKPOINTS)


def resumes_in_place(cfg: TrainConfig) -> bool:
    """Whether ``cfg`` continues the run it resumes from (``--resume RUN/last.pt --out RUN``)."""
    return cfg.resume is not None and Path(cfg.resume).resolve().parent == Path(cfg.out).resolve()


def check_run_output(cfg: TrainConfig) -> bool:
    """Refuse an unusable ``out`` before any work; returns whether an existing run is to be replaced.

    A new or empty directory is written in place, as is the run being resumed in place. Anything else that
    exists is replaced only with ``overwrite`` and only if it is a run (:func:`is_run_dir`); the new run is
    then built in a hidden sibling and swapped in at the end, so the old one survives a crash.
    """
    out = Path(cfg.out)
    if resumes_in_place(cfg) or (out.is_dir() and not out.is_symlink() and not any(out.iterdir())):
        check_writable_output(out / RUN_CHECKPOINTS[0], "file", True, is_ours=lambda p: True, what="checkpoint")
        return False
    check_writable_output(out, "directory", cfg.overwrite, is_ours=is_run_dir, what="run")
    return out.exists()


def check_resume(cfg: TrainConfig, payload: dict, mcfg) -> None:
    """Refuse, before any step, a checkpoint that this config cannot continue: another model config, no
    optimizer state, or auxiliary heads (reconstruction decoder, shape read-out) that do not match."""
    where = f"cannot resume from {cfg.resume}"
    diff = config_mismatch(payload["model_config"], mcfg)
    if diff:
        raise CheckpointError(f"{where}: another model config ({'; '.join(diff)})")
    if payload.get("optimizer") is None:
        raise CheckpointError(f"{where}: it holds no optimizer state (a shipped checkpoint); resume from RUN/last.pt")
    stored = payload.get("train_config", {})
    for name, head in (("reconstruction_weight", "aux_decoder"), ("shape_weight", "aux_shape")):
        if (getattr(cfg, name) > 0) != (payload.get(head) is not None):
            raise CheckpointError(f"{where}: it was trained with {name} {stored.get(name)!r}, this run has "
                                  f"{getattr(cfg, name)!r}; both must be 0 or both > 0")
    if cfg.shape_weight > 0 and stored.get("shape_order", cfg.shape_order) != cfg.shape_order:
        raise CheckpointError(f"{where}: its shape read-out has shape_order {stored['shape_order']}, this run "
                              f"asks for {cfg.shape_order}")


def train(cfg: TrainConfig, progress: bool = True) -> dict:
    """Train a world model as configured; returns the metrics dict (also written to RUN/metrics.json).

    Options and the output are checked before any work (:meth:`TrainConfig.validate`, :func:`check_run_output`).
    """
    cfg.validate()
    if check_run_output(cfg):
        with atomic_directory(cfg.out, overwrite=True, is_ours=is_run_dir, what="run") as tmp:
            return _train(cfg, tmp, progress)
    return _train(cfg, Path(cfg.out), progress)


def _train(cfg: TrainConfig, out: Path, progress: bool) -> dict:
    """The training run of :func:`train`, writing to ``out``."""
    device = resolve_device(cfg.device)
    ds: OfflineDataset = load_dataset(cfg.data)
    mcfg = replace(model_preset(cfg.preset), image_size=ds.image_size)
    payload = read_checkpoint(cfg.resume) if cfg.resume else None
    if payload is not None:
        check_resume(cfg, payload, mcfg)
    torch.manual_seed(cfg.seed)
    model = WorldModel(mcfg).to(device)
    s = ds.stats
    model.set_normalization(s["proprio_mean"], s["proprio_std"], s["action_mean"], s["action_std"])
    aux = None
    if cfg.reconstruction_weight > 0:
        aux = Decoder(mcfg).to(device)
        init_decoder_bias(aux, ds["train"].frames[:, 0])
    shape = None
    if cfg.shape_weight > 0:
        frames = ds["train"].frames  # (N, T+1, S, S, 3): a fixed sample of ~2,500 frames sets the target scale
        sample = frames[:: max(1, len(frames) // 256), ::10]
        shape = ShapeHead(mcfg.visual_dim, sample.reshape(-1, *sample.shape[2:]), cfg.shape_order).to(device)
    opt = make_optimizer(model, cfg, aux, shape)
    weights = cfg.loss_weights()
    for g in opt.param_groups:
        g["base_lr"] = g["lr"]
    step, epoch, metrics = 0, 0, {"epochs": [], "train_log": []}
    best = math.inf
    if payload is not None:
        model.load_state_dict(payload["state_dict"])
        if aux is not None:
            aux.load_state_dict(payload["aux_decoder"])
        if shape is not None:
            shape.load_state_dict(payload["aux_shape"])
        opt.load_state_dict(payload["optimizer"])
        step, epoch, metrics = payload["step"], payload["epoch"], payload["metrics"]
        if (out / "model.pt").is_file():  # resuming in place: beat the best epoch so far to replace it
            best = min((selection_score(r) for r in metrics["epochs"]), default=math.inf)
    train_w = split_windows(ds, "train", training_window(cfg, mcfg), "lower --window or collect longer "
                            "trajectories (--steps)")
    val_w = split_windows(ds, "test", mcfg.history, "collect with a --test-fraction that holds out at least one "
                          "trajectory, and --steps of at least "
                          f"{mcfg.history * FRAMESKIP}")
    roll_w = WindowDataset(ds["test"], history=ROLLOUT_STEPS)
    check_memory("batch_size", cfg.batch_size, lambda b: step_peak_bytes(mcfg, b, train_w.history + 1), 2,
                 f"the activations of {train_w.history + 1} frames of {mcfg.image_size} px per window kept for the "
                 "backward pass")
    if len(roll_w) == 0:
        metrics["selection_metric"] = (f"val_pred (the test trajectories' {ds['test'].states.shape[1] - 1} steps are "
                                       f"shorter than the {ROLLOUT_STEPS * FRAMESKIP} of the {ROLLOUT_STEPS}-step "
                                       "validation rollout: val_rollout5 is None)")
        tqdm.write(f"note: model selection uses {metrics['selection_metric']}", file=sys.stderr)
    steps_per_epoch = math.ceil(len(train_w) / cfg.batch_size)
    if cfg.steps is not None:
        total_steps = cfg.steps
    elif cfg.epochs is not None or not cfg.minutes:
        total_steps = (cfg.epochs or 1) * steps_per_epoch
    else:
        total_steps = None  # time-limited: the schedule follows the wall clock
    budget_s = 60 * cfg.minutes if cfg.minutes else math.inf
    warmup = cfg.warmup_steps if total_steps is None else min(cfg.warmup_steps, total_steps // 10)
    if total_steps is not None and step >= total_steps:
        raise ValueError(f"the resumed run is already at step {step} >= the {total_steps} steps asked for; "
                         "steps and epochs count the whole run, resumed part included")
    t_start, windows_seen, log = time.perf_counter(), 0, []
    extra = {"train_config": asdict(cfg), "dataset": {"path": str(cfg.data), **ds.meta["env_config"]},
             "normalization": s}

    def progress_done() -> float:
        if total_steps is not None:
            return step / total_steps
        return (time.perf_counter() - t_start) / budget_s

    def finished() -> bool:
        return (total_steps is not None and step >= total_steps) or time.perf_counter() - t_start > budget_s

    model.train()
    bar = tqdm(total=total_steps, initial=step if total_steps else 0, desc="train", unit="step",
               disable=not progress)
    while not finished():
        rng = np.random.default_rng([cfg.seed, epoch])
        for batch in train_w.batches(cfg.batch_size, rng):
            factor = lr_factor(cfg, step, progress_done(), warmup)
            for g in opt.param_groups:
                g["lr"] = g["base_lr"] * factor
            batch = {k: v.to(device) for k, v in batch.items()}
            losses = jepa_loss(model, batch, **weights, aux=aux, shape=shape)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            opt.step()
            step += 1
            windows_seen += len(batch["pixels"])
            log.append({k: float(v.detach()) for k, v in losses.items()})
            if step % cfg.log_every == 0:
                metrics["train_log"].append({"step": step, "lr_factor": round(factor, 5),
                                             **{k: float(np.mean([r[k] for r in log])) for k in log[0]}})
                log = []
            bar.update(1)
            bar.set_postfix(loss=f"{losses['loss'].item():.4f}", pred=f"{losses['pred'].item():.4f}",
                            win_s=f"{windows_seen / (time.perf_counter() - t_start):.0f}")
            if finished():
                break
        epoch += 1
        record = {"epoch": epoch, "step": step, "elapsed_s": round(time.perf_counter() - t_start, 1),
                  "windows_per_s": round(windows_seen / (time.perf_counter() - t_start), 1),
                  **validate(model, val_w, roll_w, cfg.val_windows)}
        record["score"] = round(selection_score(record), 5)
        metrics["epochs"].append(record)
        improved = record["score"] < best
        rollout = "n/a" if record["val_rollout5"] is None else f"{record['val_rollout5']:.4f}"
        bar.write(f"epoch {epoch}: val_pred {record['val_pred']:.4f} (copy-last {record['val_copy_last']:.4f}), "
                  f"rollout5 {rollout} (x{record['score']:.3f} of copy, {selection_metric(record)}), "
                  f"latent std {record['latent_std_mean']:.3f}" + ("  [best]" if improved else ""))
        save_checkpoint(out / "last.pt", model, optimizer=opt.state_dict(), step=step, epoch=epoch,
                        metrics=metrics, aux_decoder=None if aux is None else aux.state_dict(),
                        aux_shape=None if shape is None else shape.state_dict(), **extra)
        if improved:
            best = record["score"]
            metrics["best_epoch"] = epoch
            save_checkpoint(out / "model.pt", model, optimizer=None, step=step, epoch=epoch, metrics=metrics,
                            **extra)
    bar.close()
    model, payload = load_checkpoint(out / "model.pt")  # the best epoch's weights
    if cfg.probe:
        metrics["probe_r2"] = linear_probe(model.eval(), ds["train"], ds["test"])
        if len(set(ds["test"].shapes)) > 1:
            metrics["probe_r2_by_shape"] = shape_probe(model, ds["train"], ds["test"])
    metrics.update({"train_config": asdict(cfg), "model_config": mcfg.to_dict(), "steps": step,
                    "stopped_by": "steps" if total_steps is not None and step >= total_steps else "minutes",
                    "best_epoch": metrics.get("best_epoch", epoch), "best_step": payload["step"],
                    "dataset": ds.meta["summary"]})
    save_checkpoint(out / "model.pt", model, optimizer=None, step=payload["step"], epoch=payload["epoch"],
                    metrics=metrics, **extra)
    atomic_write_json(out / "metrics.json", metrics)
    save_loss_plot(metrics, out / "loss.png")
    return metrics
