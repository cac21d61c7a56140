"""The visualisation decoder: frozen visual latents -> 64 px frames, trained after the world model.

``python -m adajepa_mini train-decoder --checkpoint RUN/model.pt`` writes ``decoder.pt`` beside the
checkpoint. A decoder file records the fingerprint of the world model it was trained on, and
:func:`load_decoder` refuses a decoder of another model.
"""
from __future__ import annotations

import hashlib
import io
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from .checkpoint import CheckpointError, load_checkpoint, load_verified, torch_file_format
from .data import check_dataset_fits, load_dataset, split_windows
from .model import Decoder, ModelConfig, WorldModel
from .settings import resolve_device
from .storage import atomic_write_bytes, check_writable_output
from .validation import SEED_RANGE, check_number

DECODER_FORMAT = "adajepa_mini.decoder"
DECODER_FILE = "decoder.pt"
"""what ``train-decoder`` writes beside a run's checkpoint unless told otherwise"""


def weights_fingerprint(model: torch.nn.Module) -> str:
    """SHA-256 of a model's state (identifies the world model a decoder was trained on)."""
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def init_decoder_bias(dec: Decoder, frames: np.ndarray) -> None:
    """Start a decoder at the mean colour (mostly white) instead of grey: tanh stays off its saturated end."""
    with torch.no_grad():
        mean = torch.from_numpy(np.asarray(frames[:: max(1, len(frames) // 512)])).float().mean((0, 1, 2)) / 127.5 - 1
        dec.out.bias.copy_(torch.atanh(mean.clamp(-0.95, 0.95)))


DECODER_RANGES: dict[str, tuple[float, float, bool]] = {
    "epochs": (1, 10_000, False), "minutes": (0.0, 7 * 24 * 60.0, True), "batch_size": (1, 4096, False),
    "lr": (0.0, 1.0, True), "seed": (*SEED_RANGE, False)}
"""(low, high, low end excluded) of each numeric decoder-training option (``minutes`` may be None)"""


@dataclass
class DecoderConfig:
    """Arguments of ``python -m adajepa_mini train-decoder``."""

    checkpoint: str
    """world-model checkpoint (model.pt) whose frozen visual latents are decoded"""
    data: str | None = None
    """dataset of the training frames (default: the one the model was trained on)"""
    out: str | None = None
    """output decoder file (default: decoder.pt beside the checkpoint)"""
    epochs: int = 1
    """passes over the training frames"""
    minutes: float | None = None
    """wall-clock budget (None: no budget; training stops at whichever comes first)"""
    batch_size: int = 64
    """frames per step"""
    lr: float = 1e-3
    """Adam learning rate"""
    seed: int = 0
    """seed for initialisation and frame order"""
    overwrite: bool = False
    """replace an existing decoder file (only a decoder; atomically)"""
    device: str = "cpu"
    """torch device ('cpu', 'cuda', 'cuda:N'); the decoder file is saved on the CPU either way"""

    def validate(self) -> "DecoderConfig":
        """Check every option before any work (one ValueError naming it); returns self."""
        for name, (lo, hi, lo_open) in DECODER_RANGES.items():
            value = getattr(self, name)
            if value is not None or name != "minutes":
                check_number(name, value, lo, hi, lo_open=lo_open, integer=isinstance(lo, int))
        if not isinstance(self.checkpoint, (str, Path)) or not str(self.checkpoint).strip():
            raise ValueError(f"checkpoint must be a path to a world-model checkpoint, got {self.checkpoint!r}")
        resolve_device(self.device)
        return self

    def output(self) -> Path:
        """Where the decoder goes."""
        return Path(self.out) if self.out else Path(self.checkpoint).with_name(DECODER_FILE)


def is_decoder_file(path: str | Path) -> bool:
    """A decoder file written by adajepa-mini (what ``train-decoder --overwrite`` may replace)."""
    return torch_file_format(path) == DECODER_FORMAT


def train_decoder(cfg: DecoderConfig | str, progress: bool = True, **options) -> dict:
    """Train a decoder from frozen visual latents to 64 px frames; saves it to ``cfg.output()``.

    ``cfg`` is a :class:`DecoderConfig`, or a checkpoint path with the other fields as ``options``
    (``train_decoder("RUN/model.pt", epochs=5)``). Options and the output are checked before any work.
    """
    cfg = cfg if isinstance(cfg, DecoderConfig) else DecoderConfig(checkpoint=str(cfg), **options)
    cfg.validate()
    path = check_writable_output(cfg.output(), "file", cfg.overwrite, is_ours=is_decoder_file, what="decoder")
    model, payload = load_checkpoint(cfg.checkpoint)
    data = cfg.data or payload["dataset"]["path"]
    ds = load_dataset(data)
    check_dataset_fits(ds, model.cfg.image_size, f"checkpoint {cfg.checkpoint}")
    for split in ("train", "test"):  # training frames, and held-out frames for the decoder's quality
        split_windows(ds, split, 0, "collect with --test-fraction > 0 and enough trajectories to hold one out")
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    dec = Decoder(model.cfg)
    opt = torch.optim.Adam(dec.parameters(), lr=cfg.lr)
    frames = ds["train"].frames.reshape(-1, *ds["train"].frames.shape[2:])
    test = ds["test"].frames.reshape(-1, *ds["test"].frames.shape[2:])
    init_decoder_bias(dec, frames[::97])
    model, dec = model.to(device), dec.to(device)
    deadline = time.perf_counter() + 60 * cfg.minutes if cfg.minutes else math.inf
    rng = np.random.default_rng(cfg.seed)
    bar = tqdm(total=cfg.epochs * math.ceil(len(frames) / cfg.batch_size), desc="decoder", unit="step", disable=not progress)
    for _ in range(cfg.epochs):
        order = rng.permutation(len(frames))
        for i in range(0, len(order), cfg.batch_size):
            pix = torch.from_numpy(frames[np.sort(order[i:i + cfg.batch_size])]).to(device)
            with torch.no_grad():
                z = model.encode_visual(pix)
            target = pix.permute(0, 3, 1, 2).float() / 127.5 - 1
            loss = F.mse_loss(dec(z), target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            bar.update(1)
            bar.set_postfix(mse=f"{loss.item():.4f}")
            if time.perf_counter() > deadline:
                break
        if time.perf_counter() > deadline:
            break
    bar.close()
    metrics = decoder_quality(model, dec, frames, test)
    save_decoder(path, dec.cpu(), model.cpu(), metrics)
    return {"decoder": str(path), **metrics}


@torch.no_grad()
def decoder_quality(model: WorldModel, dec: Decoder, train_frames: np.ndarray, test_frames: np.ndarray,
                    n: int = 512) -> dict[str, float]:
    """Decoder MSE on held-out frames against the mean-training-image baseline (pixels in [-1, 1])."""
    rng = np.random.default_rng(0)
    pick = torch.from_numpy(test_frames[np.sort(rng.choice(len(test_frames), min(n, len(test_frames)), replace=False))])
    pick = pick.to(next(dec.parameters()).device)
    target = pick.permute(0, 3, 1, 2).float() / 127.5 - 1
    mean_img = torch.from_numpy(train_frames[:: max(1, len(train_frames) // 2000)]).permute(0, 3, 1, 2).float().mean(0) / 127.5 - 1
    mean_img = mean_img.to(pick.device)
    return {"decoder_mse": float(F.mse_loss(dec(model.encode_visual(pick)), target)),
            "mean_image_mse": float(F.mse_loss(mean_img.expand_as(target), target))}


def save_decoder(path: str | Path, dec: Decoder, model: WorldModel, metrics: dict) -> None:
    """Write a decoder file (atomically) tied to ``model`` by its weights' fingerprint."""
    buf = io.BytesIO()
    torch.save({"format": DECODER_FORMAT, "model_config": model.cfg.to_dict(),
                "world_model": weights_fingerprint(model), "state_dict": dec.state_dict(), "metrics": metrics}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_decoder(path: str | Path, model: WorldModel) -> Decoder:
    """Load a decoder (verified: :func:`~adajepa_mini.checkpoint.load_verified`) and check it was trained on
    this world model."""
    payload = load_verified(path, "decoder")  # CRC-32 and finiteness checks
    if not isinstance(payload, dict) or payload.get("format") != DECODER_FORMAT:
        raise CheckpointError(f"{path} is not an adajepa-mini decoder")
    if payload["world_model"] != weights_fingerprint(model):
        raise CheckpointError(f"decoder {path} was trained on a different world model checkpoint")
    dec = Decoder(ModelConfig.from_dict(payload["model_config"]))
    dec.load_state_dict(payload["state_dict"])
    return dec.eval()
