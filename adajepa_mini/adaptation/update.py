"""The optimiser step of test-time adaptation, on stacked per-episode tensors (E, *shape), in place.

A fresh Adam every MPC step (as the official code: the first step moves each weight by ~lr, whatever
the gradient's size) or plain SGD. Episodes can be held back (``ok`` False: their rows do not move) and
scaled (``decay``: lr_decay^updates so far).
"""
from __future__ import annotations

import torch
from torch import Tensor

ADAM_BETAS, ADAM_EPS = (0.9, 0.999), 1e-8
ROW_BLOCK = 1 << 18
"""elements per episode row from which a step works row by row (its temporaries then fit in cache)"""


class Scratch:
    """Reusable buffers by key (fresh 100 MB temporaries cost page faults on every step)."""

    def __init__(self) -> None:
        self._bufs: dict[str, Tensor] = {}

    def __call__(self, key: str, like: Tensor) -> Tensor:
        """A buffer shaped like ``like`` (its leading dim may be larger and is sliced)."""
        buf = self._bufs.get(key)
        if buf is None or buf.shape[1:] != like.shape[1:] or buf.shape[0] < like.shape[0]:
            buf = self._bufs[key] = torch.empty_like(like)
        return buf[: like.shape[0]]


def optimizer_step(params: dict[str, Tensor], grads: dict[str, Tensor], lrs: dict[str, float], ok: Tensor, t: int,
                   state: dict[str, tuple[Tensor, Tensor]], decay: Tensor, optimizer: str, steps: int,
                   scratch: Scratch) -> None:
    """Step ``t`` (1-based) of ``steps`` on the stacked tensors ``params`` with ``grads`` (same keys, same
    shapes; zeroed in place where ``ok`` is False): ``optimizer`` "adam" or "sgd", lr per key, Adam
    moments kept in ``state`` across the steps of one update. Rows with ``ok`` False are left unchanged,
    row i's step is scaled by ``decay[i]``."""
    b1, b2 = ADAM_BETAS
    scaled = not bool((decay == 1).all())
    for k, w in params.items():
        g, lr = grads[k], lrs[k]
        shape = (-1, *([1] * (g.dim() - 1)))
        if not bool(ok.all()):  # in place: no fresh where/zeros temporaries; NaN -> 0
            g = g.masked_fill_(~ok.to(g.device).view(shape), 0.0)
        d = decay.to(w.device, w.dtype).view(shape)
        if optimizer == "sgd":
            w.sub_(g * d if scaled else g, alpha=lr)
        elif steps == 1:  # a fresh Adam's first step: m_hat = g, v_hat = g^2 (a step of ~lr per weight)
            num = g * d if scaled else g
            if g[0].numel() < ROW_BLOCK:
                w.addcdiv_(num, torch.abs(g, out=scratch(k, g)).add_(ADAM_EPS), value=-lr)
            else:  # row by row, so that the denominator stays in cache (an adapted encoder layer: 6 MB a row)
                den = scratch(k, g[:1])[0]
                for i in range(len(g)):
                    w[i].addcdiv_(num[i], torch.abs(g[i], out=den).add_(ADAM_EPS), value=-lr)
        else:
            m, v = state.setdefault(k, (torch.zeros_like(w), torch.zeros_like(w)))
            m.mul_(b1).add_(g, alpha=1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            denom = (v / (1 - b2 ** t)).sqrt_().add_(ADAM_EPS)
            w.addcdiv_(m * d if scaled else m, denom, value=-lr / (1 - b1 ** t))
