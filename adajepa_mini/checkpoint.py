"""World-model checkpoints: config + normalisation statistics + weights in one ``torch.save`` file.

Files hold only tensors and plain Python values, so they load with ``torch.load(weights_only=True)``;
they are written atomically. Loading checks the format and, when asked, that the stored model config
matches the requested one.
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch

from .model import ModelConfig, WorldModel
from .storage import atomic_write_bytes

FORMAT = "adajepa_mini.checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt, of another format or of another config."""


def save_checkpoint(path: str | Path, model: WorldModel, **extra: Any) -> None:
    """Save ``model`` (config, normalisation buffers, weights) plus ``extra`` plain values, atomically."""
    payload = {"format": FORMAT, "version": VERSION, "model_config": model.cfg.to_dict(),
               "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, **extra}
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint file's payload (``weights_only=True``) and check its format."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist; train one with `python -m adajepa_mini train`")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for truncated / foreign files
        raise CheckpointError(f"checkpoint {path} is corrupt or not a torch file: {e}") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an adajepa-mini checkpoint (format {FORMAT!r} expected)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path} has checkpoint version {payload.get('version')}, expected {VERSION}")
    return payload


def config_mismatch(stored: dict, requested: ModelConfig) -> list[str]:
    """Names of the fields where a stored model config differs from ``requested``."""
    want = requested.to_dict()
    return [f"{k}: checkpoint {stored.get(k)!r} vs requested {want[k]!r}" for k in want if stored.get(k) != want[k]]


def load_checkpoint(path: str | Path, expect: ModelConfig | None = None,
                    device: str | torch.device = "cpu") -> tuple[WorldModel, dict[str, Any]]:
    """Rebuild the world model from a checkpoint; returns (model in eval mode, payload)."""
    payload = read_checkpoint(path)
    if expect is not None:
        diff = config_mismatch(payload["model_config"], expect)
        if diff:
            raise CheckpointError(f"checkpoint {path} was trained with another model config: " + "; ".join(diff))
    try:
        cfg = ModelConfig.from_dict(payload["model_config"])
        model = WorldModel(cfg)
        model.load_state_dict(payload["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint {path} does not match its stored config: {e}") from e
    return model.to(device).eval(), payload
