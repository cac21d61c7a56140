"""Memory checked before work: a command estimates its peak and refuses what this machine cannot hold.

``collect`` keeps every frame in memory (:func:`adajepa_mini.data.collect_peak_bytes`); a training step holds
the activations of every frame of its batch for the backward pass (:func:`adajepa_mini.train.step_peak_bytes`).
Each is compared with the memory the kernel says is available now (``MemAvailable``), so a refusal names
the option and the largest value that fits instead of swapping or being killed halfway.
"""
from __future__ import annotations

import os
from typing import Callable

MEMORY_ENV = "ADAJEPA_MEMORY_BYTES"
"""overrides the available memory (bytes): for tests, and for a job that must leave room for others"""
RESERVE_BYTES = 512 * 2**20
"""kept free for the interpreter, torch and the OS besides the estimate"""


def available_memory_bytes() -> int:
    """The memory available to a new allocation now: ``$ADAJEPA_MEMORY_BYTES``, else Linux's ``MemAvailable``,
    else physical memory (sysconf)."""
    override = os.environ.get(MEMORY_ENV)
    if override:
        try:
            value = int(float(override))
        except ValueError:
            raise ValueError(f"${MEMORY_ENV} must be a number of bytes, got {override!r}") from None
        if value <= 0:
            raise ValueError(f"${MEMORY_ENV} must be a positive number of bytes, got {override!r}")
        return value
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def gib(n: float) -> str:
    """``n`` bytes as ``1.5 GiB``."""
    return f"{n / 2**30:.1f} GiB"


def check_memory(option: str, value: int, peak: Callable[[int], float], lowest: int, what: str) -> None:
    """Refuse ``option = value`` when ``peak(value)`` bytes (monotone in the value) plus :data:`RESERVE_BYTES`
    exceed the available memory; the ValueError names the option, the estimate, the memory and the largest
    value in [lowest, value) that fits (or says that none does). ``what``: what the estimate covers."""
    free = available_memory_bytes() - RESERVE_BYTES
    need = peak(value)
    if need <= free:
        return
    lo, hi = lowest, value - 1
    if peak(lo) > free:
        fits = f"even {option} {lowest} does not fit"
    else:
        while lo < hi:  # the largest value whose peak fits
            mid = (lo + hi + 1) // 2
            lo, hi = (mid, hi) if peak(mid) <= free else (lo, mid - 1)
        fits = f"the largest {option} that fits is {lo}"
    raise ValueError(f"{option} {value} needs about {gib(need)} of memory ({what}), more than the {gib(free)} "
                     f"available on this machine now; {fits}")
