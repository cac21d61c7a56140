"""Process-wide settings: torch thread count and device selection.

On a 2-core machine ``torch.set_num_threads(2)`` can be many times slower than one thread when the
other core is busy (see toolchain notes), so the thread count is a setting, read from the
``ADAJEPA_THREADS`` environment variable (default 1) or set with :func:`set_threads`.
"""
from __future__ import annotations

import os

import torch

from .validation import check_number

DEFAULT_THREADS = 1
THREADS_ENV = "ADAJEPA_THREADS"
MAX_THREADS = 1024


def set_threads(n: int | None = None) -> int:
    """Set torch's intra-op thread count (``None``: ``$ADAJEPA_THREADS`` or 1). Returns it."""
    n = resolve_threads(n)
    torch.set_num_threads(n)
    return n


def resolve_threads(n: int | None = None) -> int:
    """The thread count :func:`set_threads` would set (``None``: ``$ADAJEPA_THREADS`` or 1), checked, without
    setting it (a sweep sizes its worker pool by it)."""
    option = "threads"
    if n is None:
        text, option = os.environ.get(THREADS_ENV, str(DEFAULT_THREADS)), f"${THREADS_ENV}"
        try:
            n = int(text)
        except ValueError:
            raise ValueError(f"{option} must be an integer in [1, {MAX_THREADS}], got {text!r}") from None
    return check_number(option, n, 1, MAX_THREADS, integer=True)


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
