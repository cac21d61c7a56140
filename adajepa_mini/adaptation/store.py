"""Each episode's own copy of the adapted tensors, stacked ``(E, *shape)``, and calls of the base model
with them.

The base model is never written: it runs through ``torch.func.functional_call`` with an episode's
tensors as overrides (LoRA: the merged weight ``W + alpha / r * B A``). :meth:`EpisodeWeights.map` runs a
function for every episode: a chunked ``torch.func.vmap`` (math SDPA kernel, which has a vmap rule), or
a loop over episodes (``batched=False``, same results; also the fallback if vmap fails).
"""
from __future__ import annotations

import math
import warnings
from contextlib import contextmanager
from typing import Any, Callable, Iterator

import torch
import torch.nn as nn
from torch import Tensor
from torch.func import functional_call, vmap
from torch.nn.attention import SDPBackend, sdpa_kernel

from .config import AdaptConfig, lora_targets, select_parameters


@contextmanager
def eval_mode(model: nn.Module, train: bool = False) -> Iterator[None]:
    """Run with every submodule in eval mode (``train``: in train mode); restore the flags afterwards."""
    flipped = [m for m in model.modules() if m.training != train]
    try:
        for m in flipped:
            m.training = train
        yield
    finally:
        for m in flipped:
            m.training = not train


class _Apply(nn.Module):
    """Holds the base model so that functional_call can run any function of it: forward(fn, *a) = fn(model, *a)."""
    def __init__(self, model: nn.Module):
        super().__init__()
        self.m = model

    def forward(self, fn: Callable, *args: Any) -> Any:
        return fn(self.m, *args)


def stack_tree(outs: list) -> Any:
    """Stack a list of equally structured outputs (tensors, tuples, dicts) along a new dim 0."""
    first = outs[0]
    if isinstance(first, Tensor):
        return first.unsqueeze(0) if len(outs) == 1 else torch.stack(outs)
    if isinstance(first, dict):
        return {k: stack_tree([o[k] for o in outs]) for k in first}
    return type(first)(stack_tree(list(x)) for x in zip(*outs))


def index_copy_tree(base: Any, idx: Tensor, rows: Any) -> Any:
    """A copy of ``base`` (tensors/tuples) with the rows ``idx`` along dim 0 replaced by ``rows``."""
    if isinstance(base, Tensor):
        return base.index_copy(0, idx.to(base.device), rows)
    return type(base)(index_copy_tree(b, idx, r) for b, r in zip(base, rows))


class EpisodeWeights:
    """The adapted tensors of ``n_episodes`` episodes (ids 0..n-1) of ``model``, as ``cfg`` selects them.

    ``init`` holds the starting value of each adapted tensor (a base parameter, or LoRA's A and B),
    ``params`` the stacked per-episode values, one row per episode id in ``rows``.
    """

    def __init__(self, model: nn.Module, n_episodes: int, cfg: AdaptConfig):
        self.model, self.n, self.cfg = model, int(n_episodes), cfg
        self._fn = _Apply(model)
        self.lora = cfg.preset == "lora"
        dev = next(model.parameters()).device
        init: dict[str, Tensor] = {}
        if self.lora:
            self.scale, gen = cfg.lora_alpha / cfg.lora_rank, torch.Generator().manual_seed(0)
            self._base_w = {t: model.get_submodule(t).weight.detach() for t in lora_targets(model)}
            for t, w in self._base_w.items():  # A ~ U(+-1/sqrt(in)) (same for every episode), B = 0
                init[f"{t}.lora_A"] = ((torch.rand(cfg.lora_rank, w.shape[1], generator=gen) * 2 - 1)
                                       / math.sqrt(w.shape[1])).to(dev)
                init[f"{t}.lora_B"] = torch.zeros(w.shape[0], cfg.lora_rank, device=dev)
        else:
            named = dict(model.named_parameters())
            init = {k: named[k].detach().clone() for k in select_parameters(model, cfg)}
        self.init = init
        self.params = {k: v.unsqueeze(0).repeat(self.n, *([1] * v.dim())) for k, v in init.items()}
        self.rows, self._parked = list(range(self.n)), {}  # episode id of each stored row; rows set aside
        self.fallback: str | None = None
        """why the batched path fell back to the loop (None: it never did)"""

    def layout(self, ids: list[int]) -> dict[str, Tensor]:
        """Store exactly the rows of ``ids`` in this order (finished episodes are set aside once, so
        that the usual shrinking active set costs one copy, not one per step); returns the stacked tensors."""
        ids = list(ids)
        if ids != self.rows and self.params:
            rows = [self.episode(e) for e in ids]
            self._parked.update({e: {k: v.clone() for k, v in self.episode(e).items()} for e in self.rows if e not in ids})
            self.params = {k: torch.stack([r[k] for r in rows]) for k in self.params}
            for e in ids:
                self._parked.pop(e, None)
        self.rows = ids
        return self.params

    def episode(self, e: int) -> dict[str, Tensor]:
        """Episode e's adapted tensors (views of its stored row, or its set-aside copy)."""
        if e in self._parked:
            return self._parked[e]
        if e not in self.rows:
            raise ValueError(f"unknown episode id {e}: this adapter has episodes 0..{self.n - 1}")
        return {k: v[self.rows.index(e)] for k, v in self.params.items()}

    def effective(self, p: dict[str, Tensor]) -> dict[str, Tensor]:
        """One episode's adapted tensors -> functional_call overrides (LoRA: merged weights)."""
        if not self.lora:
            return {"m." + k: v for k, v in p.items()}
        return {f"m.{k[:-7]}.weight": self._base_w[k[:-7]] + self.scale * (p[k[:-7] + ".lora_B"] @ v)
                for k, v in p.items() if k.endswith(".lora_A")}

    def call(self, p: dict[str, Tensor], fn: Callable, *args: Any) -> Any:
        """fn(model, *args) with one episode's tensors ``p`` in place of the base values."""
        return functional_call(self._fn, self.effective(p), (fn, *args), tie_weights=False)

    def map(self, fn: Callable, params: dict[str, Tensor], *data: Tensor, rows: int = 1, batched: bool = True) -> Any:
        """fn(params_e, *data_e) for every episode e: chunked vmap by default, else (or on failure) a loop."""
        n = data[0].shape[0] if data else next(iter(params.values())).shape[0]
        if batched and self.cfg.batched and self.fallback is None and n > 1:
            try:
                with sdpa_kernel(SDPBackend.MATH), warnings.catch_warnings():
                    # sequence_loss's unfold has no vmap backward rule: torch loops over the (tiny) episode batch
                    warnings.filterwarnings("ignore", message=r".*batching rule for aten::unfold_backward")
                    chunk = max(1, self.cfg.chunk_rows // max(rows, 1))
                    return vmap(fn, chunk_size=chunk if chunk < n else None, randomness="different")(params, *data)
            except (RuntimeError, NotImplementedError) as e:  # an op without a batching rule
                self.fallback = f"{type(e).__name__}: {e}"
                warnings.warn(f"adaptation: vmap failed, looping over episodes instead ({self.fallback})")
        return stack_tree([fn({k: v[e] for k, v in params.items()}, *(d[e] for d in data)) for e in range(n)])

    def full_parameters(self, e: int) -> dict[str, Tensor]:
        """Episode e's full effective named parameters (base values where not adapted; LoRA merged)."""
        out = {n: p.detach() for n, p in self.model.named_parameters()}
        out.update({k[2:]: v for k, v in self.effective(self.episode(e)).items()})
        return out
