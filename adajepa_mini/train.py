"""Training the JEPA world model: the optimiser and its lr schedule, the run directory, the loop.

``python -m adajepa_mini train --data DIR --out RUN --minutes M`` writes to RUN: ``model.pt`` (the
checkpoint of the best validation epoch), ``last.pt`` (for ``--resume``), ``metrics.json`` (per-epoch
validation, probes, throughput) and ``loss.png``. The loss is :func:`adajepa_mini.objectives.jepa_loss`;
the options are :mod:`adajepa_mini.train_config`, validation and model selection
:mod:`adajepa_mini.model_selection` (both re-exported here); the visualisation decoder is trained
afterwards (:mod:`adajepa_mini.decoder`).
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from .checkpoint import FORMAT as CHECKPOINT_FORMAT
from .checkpoint import (CheckpointError, config_mismatch, load_checkpoint, read_checkpoint, save_checkpoint,
                         torch_file_format)
from .data import FRAMESKIP, OfflineDataset, WindowDataset, load_dataset, split_windows
from .decoder import init_decoder_bias
from .memory import check_memory
from .model import Decoder, ModelConfig, WorldModel, model_preset, parameter_groups
from .model_selection import (ROLLOUT_STEPS, SELECTION_METRICS, best_record, selection_metric,  # noqa: F401
                              selection_score, validate)
from .objectives import ShapeHead, jepa_loss
from .probe import linear_probe, shape_probe
from .reports import save_loss_plot
from .settings import resolve_device
from .storage import atomic_directory, atomic_write_json, check_writable_output
from .train_config import LR_SCHEDULES, OPTIONAL_FIELDS, TRAIN_RANGES, TrainConfig  # noqa: F401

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


def lr_factor(cfg: TrainConfig, step: int, progress: float, warmup: int | None = None) -> float:
    """Multiplier of every base lr at ``step``; ``progress`` in [0, 1] is the fraction of the run done;
    ``warmup`` overrides ``cfg.warmup_steps`` (short runs warm up for a tenth of their steps)."""
    if cfg.lr_schedule == "constant":
        return 1.0
    warm = min(1.0, (step + 1) / max(1, cfg.warmup_steps if warmup is None else warmup))
    cos = 0.5 * (1 + math.cos(math.pi * min(1.0, max(0.0, progress))))
    return warm * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * cos)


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


def _build(cfg: TrainConfig, mcfg: ModelConfig, ds: OfflineDataset, device) -> tuple:
    """The seeded world model (normalised with the dataset's statistics) and its auxiliary heads: the
    reconstruction decoder and the shape read-out, each None at weight 0."""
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
    return model, aux, shape


def _restore(payload: dict | None, out: Path, model: WorldModel, aux, shape, opt) -> tuple[int, int, dict, float]:
    """(step, epoch, metrics, best score so far): a fresh run's, or the resumed checkpoint's with its weights
    and optimizer state loaded (resuming in place, model.pt is replaced only by an epoch that beats it)."""
    if payload is None:
        return 0, 0, {"epochs": [], "train_log": []}, math.inf
    model.load_state_dict(payload["state_dict"])
    if aux is not None:
        aux.load_state_dict(payload["aux_decoder"])
    if shape is not None:
        shape.load_state_dict(payload["aux_shape"])
    opt.load_state_dict(payload["optimizer"])
    metrics, best = payload["metrics"], math.inf
    if (out / "model.pt").is_file():  # resuming in place: beat the best epoch so far to replace it
        best = min((selection_score(r) for r in metrics["epochs"]), default=math.inf)
    return payload["step"], payload["epoch"], metrics, best


def _windows(cfg: TrainConfig, mcfg: ModelConfig, ds: OfflineDataset, metrics: dict) -> tuple:
    """The training, validation and rollout windows, refused when a split holds none or a batch would not
    fit in memory; without rollout windows, model selection's fallback is noted in ``metrics``."""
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
    return train_w, val_w, roll_w


def _schedule(cfg: TrainConfig, n_windows: int, step: int) -> tuple[int | None, float, int]:
    """(total steps or None when the wall clock decides, time budget in s, warmup steps); refuses a resumed
    run that has already done the steps asked for."""
    steps_per_epoch = math.ceil(n_windows / cfg.batch_size)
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
    return total_steps, budget_s, warmup


def _optimizer_step(model: WorldModel, opt, batch: dict, factor: float, weights: dict, aux, shape) -> dict:
    """One gradient step at ``factor`` times every group's base lr; returns the loss terms as floats."""
    for g in opt.param_groups:
        g["lr"] = g["base_lr"] * factor
    losses = jepa_loss(model, batch, **weights, aux=aux, shape=shape)
    opt.zero_grad(set_to_none=True)
    losses["loss"].backward()
    opt.step()
    return {k: float(v.detach()) for k, v in losses.items()}


def _end_epoch(out: Path, record: dict, best: float, bar, model: WorldModel, opt, aux, shape, metrics: dict,
               extra: dict) -> float:
    """Score and report an epoch's validation ``record``, save last.pt, and model.pt when the epoch beats
    ``best``; returns the best score so far."""
    epoch, step = record["epoch"], record["step"]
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
    if not improved:
        return best
    metrics["best_epoch"] = epoch
    save_checkpoint(out / "model.pt", model, optimizer=None, step=step, epoch=epoch, metrics=metrics, **extra)
    return record["score"]


def _finish(cfg: TrainConfig, out: Path, ds: OfflineDataset, mcfg: ModelConfig, metrics: dict, step: int,
            epoch: int, total_steps: int | None, extra: dict) -> dict:
    """Reload the best epoch's weights, probe them, and write the final model.pt, metrics.json and loss.png."""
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


def _train(cfg: TrainConfig, out: Path, progress: bool) -> dict:
    """The training run of :func:`train`, writing to ``out``."""
    device = resolve_device(cfg.device)
    ds: OfflineDataset = load_dataset(cfg.data)
    mcfg = replace(model_preset(cfg.preset), image_size=ds.image_size)
    payload = read_checkpoint(cfg.resume) if cfg.resume else None
    if payload is not None:
        check_resume(cfg, payload, mcfg)
    model, aux, shape = _build(cfg, mcfg, ds, device)
    opt = make_optimizer(model, cfg, aux, shape)
    weights = cfg.loss_weights()
    for g in opt.param_groups:
        g["base_lr"] = g["lr"]
    step, epoch, metrics, best = _restore(payload, out, model, aux, shape, opt)
    train_w, val_w, roll_w = _windows(cfg, mcfg, ds, metrics)
    total_steps, budget_s, warmup = _schedule(cfg, len(train_w), step)
    t_start, windows_seen, log = time.perf_counter(), 0, []
    extra = {"train_config": asdict(cfg), "dataset": {"path": str(cfg.data), **ds.meta["env_config"]},
             "normalization": ds.stats}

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
            batch = {k: v.to(device) for k, v in batch.items()}
            losses = _optimizer_step(model, opt, batch, factor, weights, aux, shape)
            step += 1
            windows_seen += len(batch["pixels"])
            log.append(losses)
            if step % cfg.log_every == 0:
                metrics["train_log"].append({"step": step, "lr_factor": round(factor, 5),
                                             **{k: float(np.mean([r[k] for r in log])) for k in log[0]}})
                log = []
            bar.update(1)
            bar.set_postfix(loss=f"{losses['loss']:.4f}", pred=f"{losses['pred']:.4f}",
                            win_s=f"{windows_seen / (time.perf_counter() - t_start):.0f}")
            if finished():
                break
        epoch += 1
        record = {"epoch": epoch, "step": step, "elapsed_s": round(time.perf_counter() - t_start, 1),
                  "windows_per_s": round(windows_seen / (time.perf_counter() - t_start), 1),
                  **validate(model, val_w, roll_w, cfg.val_windows)}
        best = _end_epoch(out, record, best, bar, model, opt, aux, shape, metrics, extra)
    bar.close()
    return _finish(cfg, out, ds, mcfg, metrics, step, epoch, total_steps, extra)
