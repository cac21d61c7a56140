"""Process-wide settings: torch thread count and device selection.

On a 2-core machine ``torch.set_num_threads(2)`` can be many times slower than one thread when the
other core is busy (see toolchain notes), so the thread count is a setting, read from the
``ADAJEPA_THREADS`` environment variable (default 1) or set with :func:`set_threads`.
"""
from __future__ import annotations

import os

import torch

DEFAULT_THREADS = 1


def set_threads(n: int | None = None) -> int:
    """Set torch's intra-op thread count (``None``: ``$ADAJEPA_THREADS`` or 1). Returns it."""
    if n is None:
        n = int(os.environ.get("ADAJEPA_THREADS", DEFAULT_THREADS))
    if n < 1:
        raise ValueError(f"thread count must be >= 1, got {n}")
    torch.set_num_threads(n)
    return n


def resolve_device(name: str | None = None) -> torch.device:
    """Return the torch device to use: CPU by default, ``"cuda"`` only when asked for and available."""
    name = (name or "cpu").lower()
    if name == "cpu":
        return torch.device("cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} requested but CUDA is not available; use 'cpu'")
        return torch.device(name)
    raise ValueError(f"unknown device {name!r}; valid choices: 'cpu', 'cuda', 'cuda:N'")
