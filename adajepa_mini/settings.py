"""Process-wide settings: torch thread count, freed-memory reuse and device selection.

On a 2-core machine ``torch.set_num_threads(2)`` can be many times slower than one thread when the
other core is busy (see toolchain notes), so the thread count is a setting, read from the
``ADAJEPA_THREADS`` environment variable (default 1) or set with :func:`set_threads`, which every entry
point (CLI, viewer, notebooks, test suite) calls once; it also calls :func:`keep_freed_memory`.
"""
from __future__ import annotations

import ctypes
import os
import sys

import torch

from .validation import check_number

DEFAULT_THREADS = 1
THREADS_ENV = "ADAJEPA_THREADS"
MAX_THREADS = 1024


GLIBC_M_TRIM_THRESHOLD, GLIBC_M_MMAP_MAX = -1, -4  # mallopt parameter numbers (malloc.h)


def set_threads(n: int | None = None) -> int:
    """Set torch's intra-op thread count (``None``: ``$ADAJEPA_THREADS`` or 1) and keep freed memory for
    reuse (:func:`keep_freed_memory`). Returns the thread count."""
    n = resolve_threads(n)
    torch.set_num_threads(n)
    keep_freed_memory()
    return n


def keep_freed_memory() -> bool:
    """Have glibc's allocator keep freed memory for reuse instead of unmapping it (Linux only; returns whether
    it applied). Without it every tensor over 32 MB is mapped afresh and page-faulted in: the per-episode
    gradients of an adapted encoder layer (300 MB at 50 episodes) made an adaptation step about 20% slower, a
    LoRA one 2x (``benchmarks/planning_speed.py``). The process then holds on to its peak memory."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(GLIBC_M_MMAP_MAX, 0)) and bool(libc.mallopt(GLIBC_M_TRIM_THRESHOLD, 2**31 - 1))
    except (OSError, AttributeError):  # another C library (musl): leave its allocator alone
        return False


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
