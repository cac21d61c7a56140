"""Test-time adaptation (AdaJEPA, Algorithm 1) of the world model inside the MPC loop.

After each executed chunk the transition joins a buffer and each episode's own copy of the selected
weights takes U steps on the training prediction loss (``WorldModel.sequence_loss``, stop-gradient
targets). :class:`Adapter` provides the ``model_for`` / ``observe`` hooks of ``mpc.run_episodes``;
:func:`make_adapter_factory` plugs it into ``evaluation.iterate_evaluation``. Design:

- Per-episode weights are stacked ``(E, *shape)`` and the base model runs through
  ``torch.func.functional_call``: it is never written (LoRA = functional delta ``W + alpha/r B A``).
- Batched: encode, rollout and the gradient step are ``torch.func.vmap`` over episodes (rollouts in
  chunks of ~``chunk_rows`` rows, faster on CPU; math SDPA kernel, which has a vmap rule); a single
  episode is called directly. A loop over episodes (``batched=False``, same results) is the fallback
  if vmap fails and the path when a trunk stage adapts (``Encoder.trunk`` needs channels_last).
- Norm layers: eval mode during planning *and* adaptation (flags restored after): BatchNorm uses its
  running statistics, never updated (batch statistics of <= 6 frames are noise); dropout is off.
  (The official code adapts in train mode.)
- Caching: unless rb1..rb5 adapt, ``encoder.trunk`` features are cached per frame (content hash)
  when a frame first arrives, so planning and adaptation only run ``encoder.proj``.
- A fresh Adam every MPC step (as official: the first step moves each weight by ~lr) or SGD; with
  ``lr_decay`` < 1 an episode's later updates shrink geometrically (not in the paper). A
  non-finite loss or gradient skips that episode's update (counted); its weights are not written.
- Surprise gate (``gate``, not in the paper; 0 turns it off): an episode's update is applied only
  when its buffer loss exceeds the gate, so an accurate model is left alone. The gate is read from a
  forward pass, so held-back episodes cost no backward; episodes whose weights never moved plan
  through the base model directly (the frozen path's speed).
"""
from __future__ import annotations

import hashlib
import math
import re
import time
import warnings
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from fnmatch import fnmatch
from typing import Any, Callable, Iterator

import numpy as np
import torch
import torch.nn as nn
from torch import Tensor
from torch.func import functional_call, grad_and_value, vmap
from torch.nn.attention import SDPBackend, sdpa_kernel

PRESETS = ("frozen", "predlast+enclast", "predfirst+enclast", "predfirstlast+enclast", "predlast+encfirst",
           "predlast+encfrozen", "lora", "custom")
BUFFERS = ("recent", "hard", "none")
OPTIMIZERS = ("adam", "sgd")
GATE_SIGNALS = ("buffer", "newest")
ADAM_BETAS, ADAM_EPS = (0.9, 0.999), 1e-8


@dataclass
class AdaptConfig:
    """Test-time adaptation settings (validate() before running any episode)."""

    preset: str = "predlast+enclast"
    """trainable set: one of PRESETS (custom: the ``custom`` patterns)"""
    custom: tuple[str, ...] = ()
    """fnmatch patterns on named_parameters names, used when preset == "custom" (e.g. "predictor.head.*")"""
    steps: int = 1
    """U: gradient steps per adaptation (0: record losses only)"""
    pred_lr: float = 5e-4
    """lr of everything outside the image encoder (the paper's 5e-4; best of x1/x3/x10 of 5e-5 on the
    dark-shift tuning seed, results/ablation_T_dark_gd_seed100.md)"""
    enc_lr: float = 1e-4
    """lr of image-encoder parameters (10x the paper's 1e-5, chosen with pred_lr on the tuning seed)"""
    lr_scale: float = 1.0
    """multiplier on both learning rates (the paper's ablation grid)"""
    lr_decay: float = 1.0
    """an episode's n-th applied update uses lr x lr_decay^(n-1) (1 = constant, as in the paper): a fresh
    Adam moves every weight by about lr whatever the gradient, so later, smaller corrections overshoot"""
    optimizer: str = "adam"
    """adam (fresh state every MPC step, as in the official code) or sgd"""
    buffer: str = "recent"
    """recent, hard or none; "recent5" / "hard3" also set buffer_size"""
    buffer_size: int = 5
    """N: transitions kept by the recent and hard buffers"""
    every: int = 1
    """k: adapt after every k-th executed chunk (the buffer still receives every chunk)"""
    stop_grad: bool = True
    """detach the targets of the adaptation loss (False: the paper's ablation)"""
    gate: float = 0.05
    """surprise gate: update only when the loss named by ``gate_on`` before the update exceeds this
    (latent MSE; 0 = always, as in the paper). Shipped PushT model: validation loss 0.006, clean MPC
    transitions 0.005 median / 0.065 at the 99th percentile, dark 0.2, snp 0.3-0.6; 0.05 chosen on
    tuning seed 100 (results/tune_gate*_seed100.md)"""
    gate_on: str = "buffer"
    """what the gate looks at: "buffer" (the adaptation loss on the whole buffer: a lone contact spike
    on clean goals is averaged away, a shift is not) or "newest" (the newest transition only)"""
    lora_rank: int = 8
    """LoRA rank r"""
    lora_alpha: float = 16.0
    """LoRA alpha (delta = alpha / r * B A)"""
    batched: bool = True
    """vmap over episodes (False: loop over episodes; same results, for checks)"""
    chunk_rows: int = 1024
    """rollout rows per vmapped call (episodes are chunked to about this many sample rows)"""

    def __post_init__(self) -> None:
        m = re.fullmatch(r"(recent|hard)(\d+)", str(self.buffer))
        if m:
            self.buffer, self.buffer_size = m.group(1), int(m.group(2))
        self.custom = tuple(self.custom)

    def validate(self) -> "AdaptConfig":
        """Raise ValueError for any invalid knob (naming the valid choices); returns self."""
        if self.preset not in PRESETS:
            raise ValueError(f"unknown adaptation preset {self.preset!r}; valid presets: {', '.join(PRESETS)}")
        if self.preset == "custom" and not self.custom:
            raise ValueError("preset 'custom' needs parameter-name patterns in `custom`")
        if self.buffer not in BUFFERS:
            raise ValueError(f"unknown buffer {self.buffer!r}; valid buffers: recentN, hardN, none")
        if self.gate_on not in GATE_SIGNALS:
            raise ValueError(f"unknown gate_on {self.gate_on!r}; valid choices: {', '.join(GATE_SIGNALS)}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown optimizer {self.optimizer!r}; valid optimizers: {', '.join(OPTIMIZERS)}")
        if not isinstance(self.gate, (int, float)) or isinstance(self.gate, bool) or not math.isfinite(self.gate) \
                or self.gate < 0:
            raise ValueError(f"gate must be a finite number >= 0, got {self.gate!r}")
        if not isinstance(self.lr_decay, (int, float)) or isinstance(self.lr_decay, bool) \
                or not (0 < self.lr_decay <= 1):
            raise ValueError(f"lr_decay must be a number in (0, 1], got {self.lr_decay!r}")
        for name in ("pred_lr", "enc_lr", "lr_scale", "lora_alpha"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        for name, lo in (("buffer_size", 1), ("steps", 0), ("every", 1), ("lora_rank", 1), ("chunk_rows", 1)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        return self

    def to_dict(self) -> dict:
        """JSON-friendly dict (the buffer written as e.g. "recent5")."""
        d = asdict(self)
        d["custom"] = list(self.custom)
        d["buffer"] = self.buffer if self.buffer == "none" else f"{self.buffer}{self.buffer_size}"
        return d


def preset_patterns(preset: str, depth: int) -> list[str]:
    """Parameter-name patterns of a named preset (predictor with ``depth`` blocks); [] for frozen/lora."""
    if preset in ("frozen", "lora", "custom"):
        return []
    last, first, norm = f"predictor.blocks.{depth - 1}.*", "predictor.blocks.0.*", "predictor.norm.*"
    pred, enc = preset.split("+")
    return ({"predlast": [last, norm], "predfirst": [first], "predfirstlast": [first, last, norm]}[pred]
            + {"enclast": ["encoder.proj.*"], "encfirst": ["encoder.rb1.*"], "encfrozen": []}[enc])


def select_parameters(model: nn.Module, cfg: AdaptConfig) -> list[str]:
    """Names of the base parameters a (non-LoRA) preset adapts; a pattern matching nothing raises."""
    cfg.validate()
    pats = list(cfg.custom) if cfg.preset == "custom" else preset_patterns(cfg.preset, len(model.predictor.blocks))
    names = [n for n, _ in model.named_parameters()]
    for p in pats:
        if not any(fnmatch(n, p) for n in names):
            raise ValueError(f"parameter pattern {p!r} matches no parameter of the model")
    return [n for n in names if any(fnmatch(n, p) for p in pats)]


def lora_targets(model: nn.Module) -> list[str]:
    """Module names of every nn.Linear in the image encoder and the predictor (LoRA targets)."""
    return [n for n, m in model.named_modules() if isinstance(m, nn.Linear) and n.startswith(("encoder.", "predictor."))]


@contextmanager
def eval_mode(model: nn.Module) -> Iterator[None]:
    """Run with every submodule in eval mode; restore the training flags afterwards."""
    training = [m for m in model.modules() if m.training]
    try:
        for m in training:
            m.training = False
        yield
    finally:
        for m in training:
            m.training = True


class _Apply(nn.Module):
    """Holds the base model so that functional_call can run any function of it: forward(fn, *a) = fn(model, *a)."""
    def __init__(self, model: nn.Module):
        super().__init__()
        self.m = model

    def forward(self, fn: Callable, *args: Any) -> Any:
        return fn(self.m, *args)


def _head(m: nn.Module, feats: Tensor, proprio: Tensor) -> Tensor:
    """Trunk features + raw proprio -> observation latents (encoder.proj and the proprio encoder)."""
    return torch.cat([m.encoder.proj(feats), m.encode_proprio(proprio)], dim=-1)


def _loss_terms(m: nn.Module, x: Tensor, pr: Tensor, a: Tensor, stop_grad: bool, cached: bool):
    """Buffer segments x (S, L, ...) -> (mean loss, (per-segment losses (S,), newest-transition loss))."""
    S, L = x.shape[:2]
    xf, pf = x.flatten(0, 1), pr.flatten(0, 1)
    z = (_head(m, xf, pf) if cached else m.encode(xf, pf)).reshape(S, L, -1)
    loss = m.sequence_loss(z, a, stop_grad)
    seg = torch.stack([m.sequence_loss(z[s:s + 1], a[s:s + 1]) for s in range(S)]) if S > 1 else loss[None]
    return loss, (seg, m.sequence_loss(z[-1:, -2:], a[-1:, -1:]))


def _stack_tree(outs: list) -> Any:
    """Stack a list of equally structured outputs (tensors, tuples, dicts) along a new dim 0."""
    first = outs[0]
    if isinstance(first, Tensor):
        return first.unsqueeze(0) if len(outs) == 1 else torch.stack(outs)
    if isinstance(first, dict):
        return {k: _stack_tree([o[k] for o in outs]) for k in first}
    return type(first)(_stack_tree(list(x)) for x in zip(*outs))


def _index_copy_tree(base: Any, idx: Tensor, rows: Any) -> Any:
    """A copy of ``base`` (tensors/tuples) with the rows ``idx`` along dim 0 replaced by ``rows``."""
    if isinstance(base, Tensor):
        return base.index_copy(0, idx.to(base.device), rows)
    return type(base)(_index_copy_tree(b, idx, r) for b, r in zip(base, rows))


class AdaptedModel:
    """The model as seen by the planner for episodes ``ids`` (leading dims follow their order)."""

    def __init__(self, adapter: "Adapter", ids: list[int]):
        self.adapter, self.ids = adapter, list(ids)
        self.params = adapter._layout(self.ids)
        base = adapter.model
        self.cfg, self.obs_dim, self.visual_dim = base.cfg, base.obs_dim, base.visual_dim

    def parameters(self):
        """The base model's parameters (planners freeze these; per-episode tensors never need grads)."""
        return self.adapter.model.parameters()

    def normalize_actions(self, a: Tensor) -> Tensor:
        return self.adapter.model.normalize_actions(a)

    def denormalize_actions(self, a: Tensor) -> Tensor:
        return self.adapter.model.denormalize_actions(a)

    def encode(self, pixels: Any, proprio: Any) -> Tensor:
        """(E, ..., H, W, 3) images + (E, ..., 4) proprio -> (E, ..., obs_dim) with each episode's weights."""
        return self.adapter._encode(self.params, pixels, proprio, self.ids)

    def rollout(self, z_hist: Tensor, a_hist: Tensor | None, actions: Tensor) -> Tensor:
        """WorldModel.rollout with per-episode weights; actions (E*N, H, 10) are episode-major."""
        return self.adapter._rollout(self.params, z_hist, a_hist, actions, self.ids)


class Adapter:
    """Per-episode test-time adaptation of ``model`` for ``n_episodes`` episodes (ids 0..n-1)."""

    def __init__(self, model: nn.Module, n_episodes: int, cfg: AdaptConfig | None = None):
        self.cfg = cfg = (cfg or AdaptConfig()).validate()
        self.model, self.n = model, int(n_episodes)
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
        self.lrs = {k: (cfg.enc_lr if k.startswith("encoder.") else cfg.pred_lr) * cfg.lr_scale for k in init}
        self.enc_keys = [k for k in init if k.startswith(("encoder.", "proprio_encoder."))]
        self.dyn_keys = [k for k in init if k not in self.enc_keys]
        self.trunk_adapted = any(k.startswith("encoder.") and not k.startswith("encoder.proj.") for k in init)
        self.buffers: list[list[dict]] = [[] for _ in range(self.n)]
        self.count, self.skips, self.updates = [0] * self.n, [0] * self.n, [0] * self.n
        """per episode: chunks buffered, updates skipped (non-finite), updates applied (> 0: its weights moved,
        so it plans with its own copy; untouched episodes plan with the base model)"""
        self._cache: OrderedDict[bytes, Tensor] = OrderedDict()
        self.cache_size = 16 * self.n + 64
        self._scratch_bufs: dict[str, Tensor] = {}
        self.fallback: str | None = None
        """why the batched path fell back to the loop (None: it never did)"""

    # -- per-episode weights
    def model_for(self, episode_ids: list[int]) -> AdaptedModel:
        """The planning model of these episodes (their current adapted weights)."""
        return AdaptedModel(self, episode_ids)

    def _layout(self, ids: list[int]) -> dict[str, Tensor]:
        """Store exactly the rows of ``ids`` in this order (finished episodes are set aside once, so
        that the usual shrinking active set costs one copy, not one per step); returns the stacked tensors."""
        ids = list(ids)
        if ids != self.rows and self.params:
            rows = [self._episode(e) for e in ids]
            self._parked.update({e: {k: v.clone() for k, v in self._episode(e).items()} for e in self.rows if e not in ids})
            self.params = {k: torch.stack([r[k] for r in rows]) for k in self.params}
            for e in ids:
                self._parked.pop(e, None)
        self.rows = ids
        return self.params

    def _episode(self, e: int) -> dict[str, Tensor]:
        """Episode e's adapted tensors (views of its stored row, or its set-aside copy)."""
        if e in self._parked:
            return self._parked[e]
        if e not in self.rows:
            raise ValueError(f"unknown episode id {e}: this adapter has episodes 0..{self.n - 1}")
        return {k: v[self.rows.index(e)] for k, v in self.params.items()}

    def _effective(self, p: dict[str, Tensor]) -> dict[str, Tensor]:
        """One episode's adapted tensors -> functional_call overrides (LoRA: merged weights)."""
        if not self.lora:
            return {"m." + k: v for k, v in p.items()}
        return {f"m.{k[:-7]}.weight": self._base_w[k[:-7]] + self.scale * (p[k[:-7] + ".lora_B"] @ v)
                for k, v in p.items() if k.endswith(".lora_A")}

    def _call(self, p: dict[str, Tensor], fn: Callable, *args: Any) -> Any:
        return functional_call(self._fn, self._effective(p), (fn, *args), tie_weights=False)

    def _map(self, fn: Callable, params: dict[str, Tensor], *data: Tensor, rows: int = 1, batched: bool = True) -> Any:
        """fn(params_e, *data_e) for every episode e: chunked vmap by default, else (or on failure) a loop."""
        if batched and self.cfg.batched and self.fallback is None and data[0].shape[0] > 1:
            try:
                with sdpa_kernel(SDPBackend.MATH), warnings.catch_warnings():
                    # sequence_loss's unfold has no vmap backward rule: torch loops over the (tiny) episode batch
                    warnings.filterwarnings("ignore", message=r".*batching rule for aten::unfold_backward")
                    chunk = max(1, self.cfg.chunk_rows // max(rows, 1))
                    return vmap(fn, chunk_size=chunk if chunk < data[0].shape[0] else None)(params, *data)
            except (RuntimeError, NotImplementedError) as e:  # an op without a batching rule
                self.fallback = f"{type(e).__name__}: {e}"
                warnings.warn(f"adaptation: vmap failed, looping over episodes instead ({self.fallback})")
        return _stack_tree([fn({k: v[e] for k, v in params.items()}, *(d[e] for d in data))
                            for e in range(data[0].shape[0])])

    def episode_parameters(self, e: int) -> dict[str, Tensor]:
        """Episode e's full effective named parameters (base values where not adapted; LoRA merged)."""
        out = {n: p.detach() for n, p in self.model.named_parameters()}
        out.update({k[2:]: v for k, v in self._effective(self._episode(e)).items()})
        return out

    # -- encoding and imagination
    def features(self, pixels: Any) -> Tensor:
        """Trunk features (..., F) of uint8 frames (..., H, W, 3), cached by frame content."""
        x = torch.as_tensor(pixels)
        if x.dtype != torch.uint8:
            with torch.no_grad(), eval_mode(self.model):
                return self.model.trunk_features(x)
        flat = x.reshape(-1, *x.shape[-3:]).cpu().numpy()
        keys = [hashlib.blake2b(f.tobytes(), digest_size=16).digest() for f in flat]
        missing = list(dict.fromkeys(k for k in keys if k not in self._cache))
        if missing:
            first = {k: i for i, k in reversed(list(enumerate(keys)))}
            with torch.no_grad(), eval_mode(self.model):
                new = self.model.trunk_features(torch.from_numpy(np.stack([flat[first[k]] for k in missing])))
            self._cache.update(zip(missing, new))
        out = torch.stack([self._cache[k] for k in keys]).reshape(*x.shape[:-3], -1)
        for k in keys:
            self._cache.move_to_end(k)
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return out

    def _by_episode(self, ids: list[int], base: Callable, adapted: Callable, params: dict[str, Tensor],
                    *data: Tensor) -> Tensor:
        """adapted(params, *data) for the episodes whose weights moved, base(*data) for the others
        (same result, far cheaper: a gated or not yet adapted episode plans like a frozen one)."""
        moved = torch.tensor([self.updates[e] > 0 for e in ids])
        if bool(moved.all()):
            return adapted(params, *data)
        if not bool(moved.any()):
            return base(*data)
        dev = data[0].device
        ti, ui = moved.nonzero()[:, 0].to(dev), (~moved).nonzero()[:, 0].to(dev)
        out_t = adapted({k: v.index_select(0, ti) for k, v in params.items()}, *(d.index_select(0, ti) for d in data))
        out_u = base(*(d.index_select(0, ui) for d in data))
        return torch.cat([out_t, out_u]).index_select(0, torch.argsort(torch.cat([ti, ui])))

    def _encode(self, params: dict[str, Tensor], pixels: Any, proprio: Any, ids: list[int]) -> Tensor:
        dev = self.model.proprio_mean.device
        pixels, proprio = torch.as_tensor(pixels, device=dev), torch.as_tensor(proprio, device=dev).float()
        ep = {k: params[k] for k in self.enc_keys}
        rows = math.prod(proprio.shape[1:-1])
        with eval_mode(self.model):
            if self.trunk_adapted:
                return self._by_episode(
                    ids, self.model.encode, lambda q, x, pr: self._map(
                        lambda p, x, pr: self._call(p, lambda m, x, pr: m.encode(x, pr), x, pr),
                        q, x, pr, rows=rows, batched=False), ep, pixels, proprio)
            feats = self.features(pixels).to(dev)
            if not ep:
                return _head(self.model, feats, proprio)
            return self._by_episode(ids, lambda f, pr: _head(self.model, f, pr), lambda q, f, pr: self._map(
                lambda p, f, pr: self._call(p, _head, f, pr), q, f, pr, rows=rows), ep, feats, proprio)

    def _rollout(self, params: dict[str, Tensor], z_hist: Tensor, a_hist: Tensor | None, actions: Tensor,
                 ids: list[int]) -> Tensor:
        dp = {k: params[k] for k in self.dyn_keys}
        if not dp or not any(self.updates[e] for e in ids):
            with eval_mode(self.model):
                return self.model.rollout(z_hist, a_hist, actions)
        E = next(iter(dp.values())).shape[0]
        (B, H, A), (B0, h, D) = actions.shape, z_hist.shape
        if a_hist is None:
            a_hist = actions.new_zeros(B0, 0, A)
        if B % E or B0 not in (1, E, B):
            raise ValueError(f"rollout of {E} episodes: actions {tuple(actions.shape)} must have E*N rows and "
                             f"z_hist {tuple(z_hist.shape)} 1, E or E*N")
        N = B // E
        if B0 == 1:
            z_hist, a_hist = z_hist.expand(E, -1, -1), a_hist.expand(E, -1, -1)
        n0 = N if B0 == B else 1
        zh, ah = z_hist.reshape(E, n0, h, D), a_hist.reshape(E, n0, *a_hist.shape[1:])
        fn = lambda p, zh, ah, ac: self._call(p, lambda m, *a: m.rollout(*a), zh, ah, ac)  # noqa: E731
        base = lambda zh, ah, ac: self.model.rollout(  # noqa: E731
            zh.flatten(0, 1), ah.flatten(0, 1), ac.flatten(0, 1)).reshape(*ac.shape[:2], H + 1, -1)
        with eval_mode(self.model):
            out = self._by_episode(ids, base, lambda q, *d: self._map(fn, q, *d, rows=N),
                                   dp, zh, ah, actions.reshape(E, N, H, A))
        return out.reshape(B, H + 1, -1)

    # -- adaptation
    def _push(self, e: int, tr: dict) -> None:
        """Add a transition to episode e's buffer, evicting by the buffer's rule."""
        pix = np.stack(tr["pixels"])
        x = torch.from_numpy(pix) if self.trunk_adapted else self.features(pix)
        seg = {"x": x, "p": torch.as_tensor(np.stack(tr["proprio"]), dtype=torch.float32),
               "a": torch.as_tensor(tr["action"], dtype=torch.float32).reshape(-1), "score": math.inf}
        buf, N = self.buffers[e], self.cfg.buffer_size
        if self.cfg.buffer == "none":
            buf.clear()
        elif self.cfg.buffer == "recent" and len(buf) >= N:
            del buf[: len(buf) - N + 1]
        elif self.cfg.buffer == "hard" and len(buf) >= N:  # drop the lowest-scored old segments
            for i in sorted(sorted(range(len(buf)), key=lambda i: buf[i]["score"])[: len(buf) - N + 1], reverse=True):
                del buf[i]
        buf.append(seg)
        self.count[e] += 1

    def _data(self, e: int) -> tuple[Tensor, Tensor, Tensor]:
        """Episode e's buffer as segments: x (S, L, ...), proprio (S, L, 4), actions (S, L-1, 10)."""
        buf = self.buffers[e]
        if self.cfg.buffer == "recent":  # one contiguous sequence of len(buf) + 1 frames
            x = torch.cat([buf[0]["x"][:1]] + [s["x"][1:] for s in buf])[None]
            p = torch.cat([buf[0]["p"][:1]] + [s["p"][1:] for s in buf])[None]
            return x, p, torch.stack([s["a"] for s in buf])[None]
        return (torch.stack([s["x"] for s in buf]), torch.stack([s["p"] for s in buf]),
                torch.stack([s["a"] for s in buf])[:, None])

    def observe(self, episode_ids: list[int], transitions: list[dict]) -> list[dict]:
        """Buffer each episode's executed transition, adapt its weights; one record per episode."""
        t0 = time.perf_counter()
        recs: dict[int, dict] = {}
        with torch.no_grad(), eval_mode(self.model):
            self._layout(episode_ids)
            for e, tr in zip(episode_ids, transitions):
                self._push(e, tr)
            groups: dict[tuple, list[int]] = {}
            for e in episode_ids:  # equal buffer shapes (episodes run in lockstep) share one vmapped call
                adapt = self.cfg.steps > 0 and bool(self.params) and self.count[e] % self.cfg.every == 0
                groups.setdefault((len(self.buffers[e]), adapt), []).append(e)
            for (_, adapt), ids in groups.items():
                recs.update(self._adapt(ids, adapt))
        ms = 1000 * (time.perf_counter() - t0) / max(len(episode_ids), 1)
        for r in recs.values():
            r["adapt_ms"] = round(ms, 3)
        return [recs[e] for e in episode_ids]

    def _adapt(self, ids: list[int], adapt: bool) -> dict[int, dict]:
        """Losses before, U optimiser steps, losses after, for episodes with equal buffer shapes.

        The gate is checked on a forward pass first, so held-back episodes cost no backward."""
        cfg, params = self.cfg, self.params
        dev = self.model.proprio_mean.device
        idx = torch.as_tensor([self.rows.index(e) for e in ids], device=dev)
        if ids != self.rows:  # a subset (episodes whose buffers differ in shape): work on a copy
            params = {k: v.index_select(0, idx) for k, v in params.items()}
        x, p, a = (torch.stack(t).to(dev) for t in zip(*(self._data(e) for e in ids)))
        cached, rows = not self.trunk_adapted, x.shape[1] * x.shape[2]
        terms = lambda q, x, p, a: self._call(q, _loss_terms, x, p, a, cfg.stop_grad, cached)  # noqa: E731
        skipped = torch.zeros(len(ids), dtype=torch.bool)
        gated = torch.zeros(len(ids), dtype=torch.bool)
        check = not adapt or cfg.gate > 0  # without a gate the first gradient call gives the loss before
        before = after = self._map(terms, params, x, p, a, rows=rows, batched=cached) if check else None
        if adapt and cfg.gate > 0:  # not surprised: no update (NaN is never <= gate: it goes on and is skipped)
            gated = ((before[0] if cfg.gate_on == "buffer" else before[1][1]) <= cfg.gate).cpu()
        act = (~gated).nonzero()[:, 0]
        if adapt and len(act):
            # most episodes update: run them all and mask the held-back ones (no row copies); else a subset
            use = torch.arange(len(ids)) if 2 * len(act) > len(ids) else act
            whole, live, ud = len(use) == len(ids), (~gated)[use], use.to(dev)
            sub = params if whole else {k: v.index_select(0, ud) for k, v in params.items()}
            xs, ps, as_ = (x, p, a) if whole else (t.index_select(0, ud) for t in (x, p, a))
            decay = torch.tensor([cfg.lr_decay ** self.updates[ids[i]] for i in use.tolist()])
            state: dict[str, tuple[Tensor, Tensor]] = {}
            bad = torch.zeros(len(use), dtype=torch.bool)
            for u in range(cfg.steps):
                grads, out = self._map(grad_and_value(terms, has_aux=True), sub, xs, ps, as_,
                                       rows=rows, batched=cached)
                before = out if before is None else before  # (gate 0: every row is in `use`)
                ok = torch.isfinite(out[0]).cpu()
                for g in grads.values():
                    ok &= torch.isfinite(g.flatten(1).sum(1)).cpu()
                bad |= ~ok & live
                self._step(sub, grads, ok & live, u + 1, state, decay)
            after = self._map(terms, sub, xs, ps, as_, rows=rows, batched=cached)
            skipped[use] = bad
            if not whole:  # (in the whole batch, held-back rows' weights did not move: after == before there)
                for k, v in sub.items():
                    params[k].index_copy_(0, ud, v)
                after = _index_copy_tree(before, ud, after)
            if params is not self.params:  # write the copies back
                for k, v in params.items():
                    self.params[k].index_copy_(0, idx, v)
        change = [math.hypot(*(torch.linalg.vector_norm(torch.sub(v[i], self.init[k], out=self._scratch(k + "/1", v[i])))
                               .item() for k, v in params.items())) for i in range(len(ids))]  # no fresh temporaries
        recs = {}
        for i, e in enumerate(ids):
            self.skips[e] += int(skipped[i])
            self.updates[e] += int(adapt and not bool(skipped[i] or gated[i]))
            for s, score in zip(self.buffers[e], after[1][0][i].tolist()):
                s["score"] = score  # hard buffer: re-scored after the update
            recs[e] = {"loss_before": float(before[0][i]), "loss_after": float(after[0][i]),
                       "new_loss_before": float(before[1][1][i]), "skipped": bool(skipped[i]),
                       "skips": self.skips[e], "gated": bool(gated[i]),
                       "updated": adapt and not bool(skipped[i] or gated[i]),
                       "param_change": float(change[i]), "buffer": len(self.buffers[e])}
        return recs

    def _scratch(self, key: str, like: Tensor) -> Tensor:
        """A reusable buffer shaped like ``like`` (fresh 100 MB temporaries cost page faults on every step)."""
        buf = self._scratch_bufs.get(key)
        if buf is None or buf.shape[1:] != like.shape[1:] or buf.shape[0] < like.shape[0]:
            buf = self._scratch_bufs[key] = torch.empty_like(like)
        return buf[: like.shape[0]]

    def _step(self, params: dict[str, Tensor], grads: dict[str, Tensor], ok: Tensor, t: int,
              state: dict[str, tuple[Tensor, Tensor]], decay: Tensor) -> None:
        """One in-place optimiser step on the stacked tensors; episodes with ok False are left unchanged,
        episode i's step is scaled by decay[i] (lr_decay^updates so far)."""
        cfg, (b1, b2) = self.cfg, ADAM_BETAS
        scaled = not bool((decay == 1).all())
        for k, w in params.items():
            g, lr = grads[k], self.lrs[k]
            shape = (-1, *([1] * (g.dim() - 1)))
            if not bool(ok.all()):  # in place: no fresh where/zeros temporaries; NaN -> 0
                g = g.masked_fill_(~ok.to(g.device).view(shape), 0.0)
            d = decay.to(w.device, w.dtype).view(shape)
            if cfg.optimizer == "sgd":
                w.sub_(g * d if scaled else g, alpha=lr)
            elif cfg.steps == 1:  # a fresh Adam's first step: m_hat = g, v_hat = g^2 (a step of ~lr per weight)
                w.addcdiv_(g * d if scaled else g, torch.abs(g, out=self._scratch(k, g)).add_(ADAM_EPS), value=-lr)
            else:
                m, v = state.setdefault(k, (torch.zeros_like(w), torch.zeros_like(w)))
                m.mul_(b1).add_(g, alpha=1 - b1)
                v.mul_(b2).addcmul_(g, g, value=1 - b2)
                denom = (v / (1 - b2 ** t)).sqrt_().add_(ADAM_EPS)
                w.addcdiv_(m * d if scaled else m, denom, value=-lr / (1 - b1 ** t))


def make_adapter_factory(cfg: AdaptConfig) -> Callable[[nn.Module, int], Adapter] | None:
    """``adapter_factory(model, n_episodes)`` for evaluation.iterate_evaluation (None for frozen).

    The config is validated here, before any episode runs.
    """
    cfg.validate()
    if cfg.preset == "frozen":
        return None
    return lambda model, n_episodes: Adapter(model, n_episodes, cfg)
