"""Normalisation statistics that follow the test stream: each episode's own BatchNorm running statistics.

The reference adapts with the encoder in train mode: inside the adaptation loss every BatchNorm layer
normalises the buffer's frames with their batch statistics, and its running mean / variance move toward
them (PyTorch's momentum rule); planning then runs in eval mode on the moved statistics. Here each
episode keeps its own running statistics of every BatchNorm layer, stacked ``(E, C)`` like the adapted
weights, starting from the source model's (so a new episode starts exactly where the base model is).

How fast they follow is a rule (``AdaptConfig.norm_momentum`` / ``norm_prior``):

- ``momentum m``: running = (1 - m) running + m batch (m = 0.1 is PyTorch's and the reference's;
  m = 1 keeps the buffer's own statistics);
- ``prior N`` (Schneider et al. 2020): source and buffer statistics mixed with weight N / (N + n), where
  n is the number of frames the statistics come from.

The trunk (``rb1..rb5``) runs once for all episodes' frames: while :func:`stream_statistics` is active,
each BatchNorm layer normalises every row with its episode's statistics (eval) or each episode's rows with
their own batch statistics (train, recorded for the running update), so convolutions stay shared.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch
import torch.nn as nn
from torch import Tensor


def batchnorm_layers(model: nn.Module, blocks: int | None = None) -> dict[str, nn.modules.batchnorm._BatchNorm]:
    """Every BatchNorm layer of ``model`` that tracks running statistics, by module name (``blocks`` K: only
    those inside the encoder stages ``rb1..rbK``)."""
    stages = None if blocks is None else tuple(f"rb{i}." for i in range(1, blocks + 1))
    return {n: m for n, m in model.named_modules()
            if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats
            and (stages is None or n.startswith(stages))}


def _row_affine(bn: nn.modules.batchnorm._BatchNorm, mean: Tensor, var: Tensor) -> tuple[Tensor, Tensor]:
    """Per-row scale and shift (M, C) of eval-mode BatchNorm with statistics ``mean``, ``var`` (M, C)."""
    scale = torch.rsqrt(var + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight
    shift = -mean * scale
    return scale, shift if bn.bias is None else shift + bn.bias


def _grouped_forward(bn: nn.modules.batchnorm._BatchNorm, x: Tensor, rows: tuple[Tensor, Tensor] | None,
                     groups: int, record: list) -> Tensor:
    """BatchNorm of ``x`` (N, C, H, W): each row with its own statistics ``rows`` ((N, C) each), or with
    ``rows`` None each of ``groups`` equal blocks of rows with its batch statistics (appended to ``record``
    as (mean, biased var, samples per group, frames per group))."""
    N, C = x.shape[:2]
    if rows is not None:
        scale, shift = _row_affine(bn, *rows)
        return x * scale[:, :, None, None] + shift[:, :, None, None]
    xg = x.reshape(groups, N // groups, C, -1)
    var, mean = torch.var_mean(xg, dim=(1, 3), unbiased=False)
    record.append((mean.detach(), var.detach(), xg.shape[1] * xg.shape[3], xg.shape[1]))
    scale, shift = _row_affine(bn, mean, var)
    return (xg * scale[:, None, :, None] + shift[:, None, :, None]).reshape(x.shape)


@contextmanager
def stream_statistics(model: nn.Module, rows: dict[str, tuple[Tensor, Tensor]] | None = None,
                      groups: int = 1, blocks: int | None = None) -> Iterator[list]:
    """Within the block, the BatchNorm layers of ``model`` (of ``rb1..rb{blocks}``; the others keep their
    running statistics) normalise with per-row statistics ``rows`` (layer name -> (mean, var), each (N, C)
    for the N rows of the next call), or, with ``rows`` None, with the batch statistics of each of
    ``groups`` equal blocks of rows. Yields the list the batch statistics of each call are appended to, in
    layer call order. Nothing of the model is written."""
    layers, record = batchnorm_layers(model, blocks), []
    try:
        for name, bn in layers.items():
            r = None if rows is None else rows[name]
            bn.forward = lambda x, bn=bn, r=r: _grouped_forward(bn, x, r, groups, record)  # type: ignore[method-assign]
        yield record
    finally:
        for bn in layers.values():
            bn.__dict__.pop("forward", None)


class EpisodeStatistics:
    """The running statistics of every BatchNorm layer of ``model`` for ``n_episodes`` episodes.

    ``mean[name]`` / ``var[name]`` are (E, C), starting at the source model's; ``version[e]`` counts the
    updates of episode e (0: it still has the source statistics), so a feature cache can key on it.
    ``momentum`` and ``prior`` set the rule (see the module docstring; ``prior`` > 0 wins); ``blocks`` K:
    only the layers of ``rb1..rbK`` follow the stream (None: all); ``gate`` > 0: only batches whose
    :meth:`divergence` from the source reaches it (a shifted camera, not an ordinary episode).
    """

    def __init__(self, model: nn.Module, n_episodes: int, momentum: float = 0.1, prior: float = 0.0,
                 blocks: int | None = None, gate: float = 0.0):
        self.blocks, self.gate = blocks, float(gate)
        self.layers = batchnorm_layers(model, blocks)
        if not self.layers:
            raise ValueError("norm_mode 'train' needs an encoder with BatchNorm layers; this model has none "
                             "(use norm_mode 'eval')")
        self.n, self.momentum, self.prior = int(n_episodes), float(momentum), float(prior)
        self.source = {k: (m.running_mean.detach().clone(), m.running_var.detach().clone())
                       for k, m in self.layers.items()}
        self.mean = {k: s[0].unsqueeze(0).repeat(self.n, 1) for k, s in self.source.items()}
        self.var = {k: s[1].unsqueeze(0).repeat(self.n, 1) for k, s in self.source.items()}
        self.version = [0] * self.n

    def rows(self, owners: list[int]) -> dict[str, tuple[Tensor, Tensor]]:
        """Per-row statistics of rows owned by these episodes (layer -> (mean, var), each (len(owners), C))."""
        idx = torch.as_tensor(owners, dtype=torch.long)
        return {k: (self.mean[k].index_select(0, idx), self.var[k].index_select(0, idx)) for k in self.layers}

    def divergence(self, record: list) -> Tensor:
        """How far each group's batch statistics at the first layer are from the source's: the mean over
        channels of |mean - source mean| / source std + |log(var / source var)| / 2, (groups,)."""
        (k, bn), (mean, var, _, _) = next(iter(self.layers.items())), record[0]
        m0, v0 = self.source[k]
        return (((mean - m0).abs() / (v0 + bn.eps).sqrt()).mean(1)
                + 0.5 * torch.log((var + bn.eps) / (v0 + bn.eps)).abs().mean(1)).cpu()

    def follows(self, divergence: Tensor) -> Tensor:
        """Which groups (their :meth:`divergence`) are far enough from the source to follow (all, with gate 0)."""
        return divergence >= self.gate if self.gate > 0 else torch.ones(len(divergence), dtype=torch.bool)

    def update(self, ids: list[int], record: list, times: int = 1,
               follow: Tensor | None = None) -> tuple[list[bool], list[bool]]:
        """Move episodes ``ids``' statistics toward the batch statistics in ``record`` (one entry per layer,
        in module order, as :func:`stream_statistics` recorded them for groups = ids), ``times`` times.
        An episode whose batch statistics are not finite, or below the gate (``follow``, default
        :meth:`follows` of the record), keeps its own; returns (which moved, which were finite)."""
        if len(record) != len(self.layers):
            raise RuntimeError(f"recorded {len(record)} BatchNorm calls for {len(self.layers)} layers")
        finite = torch.ones(len(ids), dtype=torch.bool)
        for mean, var, _, _ in record:
            finite &= torch.isfinite(mean).all(1).cpu() & torch.isfinite(var).all(1).cpu()
        ok = finite & (self.follows(self.divergence(record)) if follow is None else follow)
        idx = torch.as_tensor(ids, dtype=torch.long)[ok]
        if not len(idx):
            return ok.tolist(), finite.tolist()
        for k, (mean, var, n, frames) in zip(self.layers, record):
            mean, var = mean[ok], var[ok] * (n / max(n - 1, 1))  # running_var is unbiased, as in PyTorch
            if self.prior > 0:  # Schneider et al.: source and batch mixed with weight N / (N + n frames)
                w = self.prior / (self.prior + frames)
                new_m = w * self.source[k][0] + (1 - w) * mean
                new_v = w * self.source[k][1] + (1 - w) * var
            else:
                keep = (1 - self.momentum) ** times
                new_m = keep * self.mean[k].index_select(0, idx) + (1 - keep) * mean
                new_v = keep * self.var[k].index_select(0, idx) + (1 - keep) * var
            self.mean[k].index_copy_(0, idx, new_m)
            self.var[k].index_copy_(0, idx, new_v)
        for e in idx.tolist():
            self.version[e] += 1
        return ok.tolist(), finite.tolist()

    def reset(self, e: int) -> None:
        """Give episode e the source statistics back."""
        for k, (m, v) in self.source.items():
            self.mean[k][e], self.var[k][e] = m, v
        self.version[e] += 1
