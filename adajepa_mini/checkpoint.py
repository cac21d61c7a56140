"""World-model checkpoints: config + normalisation statistics + weights in one ``torch.save`` file.

Files hold only tensors and plain Python values, so they load with ``torch.load(weights_only=True)``;
they are written atomically. Loading (:func:`load_verified`, behind every checkpoint read) first checks
the zip container's CRC-32 of every member (torch's own reader skips it, so a damaged file would load
with garbage or NaN weights), then refuses any non-finite floating-point tensor, then checks the format
and, when asked, that the stored model config matches the requested one.
"""
from __future__ import annotations

import io
import zipfile
import zlib
from pathlib import Path
from typing import Any, Iterator

import torch

from .envs.pushobj import recorded_physics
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


def nonfinite_tensors(obj: Any, name: str = "") -> Iterator[str]:
    """Names (``state_dict['encoder.0.weight']``, ``optimizer['state'][3]['exp_avg']``) of the floating-point
    tensors inside a nested dict / list payload that hold NaN or +-inf."""
    if isinstance(obj, torch.Tensor):
        if (obj.is_floating_point() or obj.is_complex()) and not bool(torch.isfinite(obj).all()):
            yield name or "the payload"
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from nonfinite_tensors(v, f"{name}[{k!r}]" if name else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from nonfinite_tensors(v, f"{name}[{i}]")


def load_verified(path: str | Path, what: str = "checkpoint") -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU after an integrity check; refuses non-finite tensors.

    Raises :class:`CheckpointError` naming ``what`` and the file when it is missing, is not a zip-format
    torch file, has a member whose CRC-32 does not match (damaged after writing), cannot be unpickled
    safely, or holds a tensor with NaN or +-inf (named, with the count of others).
    """
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{what} {path} is a directory, not a {what} file; give the file inside it"
                              + (" (e.g. RUN/model.pt)" if what == "checkpoint" else ""))
    if not path.is_file():
        raise CheckpointError(f"{what} {path} does not exist" + ("; train one with `python -m adajepa_mini train`"
                                                                  if what == "checkpoint" else ""))
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, NotImplementedError) as e:
        raise CheckpointError(f"{what} {path} is corrupt or not a torch file (its zip container is unreadable: "
                              f"{e})") from e
    if bad is not None:
        raise CheckpointError(f"{what} {path} is corrupt: its member {bad!r} fails the CRC-32 check "
                              "(the file was damaged after it was written); restore or re-create it")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for truncated / foreign files
        raise CheckpointError(f"{what} {path} is corrupt or not a torch file: {e}") from e
    bad_tensors = list(nonfinite_tensors(payload))
    if bad_tensors:
        more = f" (and {len(bad_tensors) - 1} more)" if len(bad_tensors) > 1 else ""
        raise CheckpointError(f"{what} {path} holds non-finite values (NaN or inf) in {bad_tensors[0]}{more}; "
                              "it comes from a diverged run or a damaged file")
    return payload


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint file's payload (:func:`load_verified`) and check its format."""
    path = Path(path)
    payload = load_verified(path, "checkpoint")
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


def torch_file_format(path: str | Path) -> str | None:
    """The ``format`` field of a project torch file (``adajepa_mini.checkpoint``, ``adajepa_mini.decoder``),
    or None for anything else: a recogniser for :func:`~adajepa_mini.storage.check_writable_output`."""
    try:
        payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception:  # not a (safe) torch file: not ours
        return None
    fmt = payload.get("format") if isinstance(payload, dict) else None
    return fmt if isinstance(fmt, str) and fmt.startswith("adajepa_mini.") else None


def trained_env(payload: dict) -> str:
    """The env family a checkpoint was trained on: ``pointmaze`` when its dataset record names maze
    layouts, else ``pushobj``."""
    return "pointmaze" if "layouts" in payload.get("dataset", {}) else "pushobj"


def trained_physics(payload: dict) -> dict[str, Any]:
    """The PushObj physics options (``contact_friction``, ``inertia``) of a checkpoint's training data, as its
    ``dataset`` record holds them; a checkpoint whose record names none was trained on friction 1 and the true
    inertia (:data:`~adajepa_mini.envs.pushobj.UNRECORDED_PHYSICS`). Episodes for the checkpoint run under these."""
    return recorded_physics(payload.get("dataset"), "checkpoint dataset record")
