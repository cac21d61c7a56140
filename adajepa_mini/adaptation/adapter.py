"""The test-time adapter (AdaJEPA, Algorithm 1): ``model_for`` / ``observe`` hooks of ``mpc.run_episodes``.

After each executed chunk the transition joins the episode's buffer (:mod:`.buffer`) and the episode's
own copy of the selected weights (:mod:`.store`) takes U optimiser steps (:mod:`.update`) on the
training prediction loss (``WorldModel.sequence_loss``, stop-gradient targets). Planning sees the
adapted weights through :class:`AdaptedModel`. See the package docstring for the design.
"""
from __future__ import annotations

import hashlib
import math
import time
from collections import OrderedDict
from typing import Any, Callable

import numpy as np
import torch
import torch.nn as nn
from torch import Tensor
from torch.func import grad_and_value

from .buffer import TransitionBuffer
from .loss import loss_terms, observation_latents
from .config import AdaptConfig
from .norm import EpisodeStatistics, batchnorm_layers, stream_statistics
from .store import EpisodeWeights, eval_mode, index_copy_tree
from .update import Scratch, optimizer_step


FOLD_MIN_ROWS = 16
"""planned sequences per episode from which a planning call folds each episode's own rotated qkv weights: below
it (GD plans one) reading an episode's weights for every position costs more than rotating its frames"""


class AdaptedModel:
    """The model as seen by the planner for episodes ``ids`` (leading dims follow their order)."""

    def __init__(self, adapter: "Adapter", ids: list[int]):
        self.adapter, self.ids = adapter, list(ids)
        self.params = adapter.weights.layout(self.ids)
        base = adapter.model
        self.cfg, self.obs_dim, self.visual_dim, self.action_dim = base.cfg, base.obs_dim, base.visual_dim, base.action_dim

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
        """WorldModel.rollout with per-episode weights; actions (E*N, H, A) are episode-major."""
        return self.adapter._rollout(self.params, z_hist, a_hist, actions, self.ids)

    def rollout_from(self, z_hist: Tensor, a_hist: Tensor | None) -> Callable[[Tensor], Tensor]:
        """WorldModel.rollout_from with per-episode weights: a rope predictor's rotations are folded into the
        shared weights once per planning call, and into each episode's own adapted ones when it plans at least
        ``FOLD_MIN_ROWS`` sequences per episode."""
        return self.adapter._rollout_from(self.params, z_hist, a_hist, self.ids)


class Adapter:
    """Per-episode test-time adaptation of ``model`` for ``n_episodes`` episodes (ids 0..n-1)."""

    def __init__(self, model: nn.Module, n_episodes: int, cfg: AdaptConfig | None = None):
        self.cfg = cfg = (cfg or AdaptConfig()).validate()
        self.model, self.n = model, int(n_episodes)
        self.weights = EpisodeWeights(model, self.n, cfg)
        init = self.weights.init
        self.lrs = {k: (cfg.enc_lr if k.startswith("encoder.") else cfg.pred_lr) * cfg.lr_scale for k in init}
        self.enc_keys = [k for k in init if k.startswith(("encoder.", "proprio_encoder."))]
        self.dyn_keys = [k for k in init if k not in self.enc_keys]
        self.trunk_adapted = any(k.startswith("encoder.") and not k.startswith("encoder.proj.") for k in init)
        self.norms = (EpisodeStatistics(model.encoder, self.n, cfg.norm_momentum, cfg.norm_prior, cfg.norm_blocks,
                                         cfg.norm_gate)
                      if cfg.resolved_norm_mode(bool(batchnorm_layers(model.encoder))) == "train" else None)
        """each episode's BatchNorm running statistics (norm_mode train), else None (the source's, fixed)"""
        if self.norms is not None and self.trunk_adapted:
            raise ValueError(f"norm_mode 'train' needs a frozen trunk (rb1..rb5), but preset {cfg.preset!r} adapts "
                             f"it; use norm_mode 'eval' or a preset that adapts at most encoder.proj")
        self.dropout = self.norms is not None and cfg.train_dropout and model.cfg.dropout > 0
        self.buffers = [TransitionBuffer(cfg.buffer, cfg.buffer_size) for _ in range(self.n)]
        self.count, self.skips, self.updates = [0] * self.n, [0] * self.n, [0] * self.n
        """per episode: chunks buffered, updates skipped (non-finite), updates applied (> 0: its weights moved,
        so it plans with its own copy; untouched episodes plan with the base model)"""
        self._cache: OrderedDict[bytes, Tensor] = OrderedDict()
        self.cache_size = 16 * self.n + 64
        self._scratch = Scratch()

    # -- per-episode weights
    @property
    def init(self) -> dict[str, Tensor]:
        """The starting value of every adapted tensor (base parameters, or LoRA's A and B)."""
        return self.weights.init

    @property
    def params(self) -> dict[str, Tensor]:
        """The adapted tensors of the stored episodes, stacked (E, *shape) in ``weights.rows`` order."""
        return self.weights.params

    @property
    def fallback(self) -> str | None:
        """Why the batched path fell back to the loop (None: it never did)."""
        return self.weights.fallback

    def model_for(self, episode_ids: list[int]) -> AdaptedModel:
        """The planning model of these episodes (their current adapted weights)."""
        return AdaptedModel(self, episode_ids)

    def episode_tensors(self, e: int) -> dict[str, Tensor]:
        """Episode e's current adapted tensors (keyed like ``init``)."""
        return self.weights.episode(e)

    def episode_parameters(self, e: int) -> dict[str, Tensor]:
        """Episode e's full effective named parameters (base values where not adapted; LoRA merged)."""
        return self.weights.full_parameters(e)

    # -- encoding and imagination
    def features(self, pixels: Any, ids: list[int] | None = None) -> Tensor:
        """Trunk features (..., F) of uint8 frames (..., H, W, 3), cached by frame content. With per-episode
        statistics (norm_mode train), ``ids`` names the episode of each leading row: a frame is encoded with
        its episode's current statistics and cached under them (a cached feature never outlives them)."""
        x = torch.as_tensor(pixels)
        if x.dtype != torch.uint8:
            with torch.no_grad(), eval_mode(self.model):
                return self.model.trunk_features(x)
        flat = x.reshape(-1, *x.shape[-3:]).cpu().numpy()
        per = len(flat) // len(ids) if ids and self.norms is not None else 0
        owner = [ids[i // per] if per and self.norms.version[ids[i // per]] else -1 for i in range(len(flat))]
        keys = [hashlib.blake2b(f.tobytes(), digest_size=16).digest()
                + (b"" if o < 0 else f"/{o}/{self.norms.version[o]}".encode()) for f, o in zip(flat, owner)]
        missing = list(dict.fromkeys(k for k in keys if k not in self._cache))
        if missing:
            first = {k: i for i, k in reversed(list(enumerate(keys)))}
            todo = [first[k] for k in missing]
            own = [i for i in todo if owner[i] >= 0]  # frames under an episode's moved statistics
            src = [i for i in todo if owner[i] < 0]
            with torch.no_grad(), eval_mode(self.model):
                if src:
                    new = self.model.trunk_features(torch.from_numpy(np.stack([flat[i] for i in src])))
                    self._cache.update((keys[i], f) for i, f in zip(src, new))
                if own:
                    rows = self.norms.rows([owner[i] for i in own])
                    with stream_statistics(self.model.encoder, rows, blocks=self.cfg.norm_blocks):
                        new = self.model.trunk_features(torch.from_numpy(np.stack([flat[i] for i in own])))
                    self._cache.update((keys[i], f) for i, f in zip(own, new))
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
                    ids, self.model.encode, lambda q, x, pr: self.weights.map(
                        lambda p, x, pr: self.weights.call(p, lambda m, x, pr: m.encode(x, pr), x, pr),
                        q, x, pr, rows=rows, batched=False), ep, pixels, proprio)
            feats = self.features(pixels, ids).to(dev)
            if not ep:
                return observation_latents(self.model, feats, proprio)
            return self._by_episode(
                ids, lambda f, pr: observation_latents(self.model, f, pr), lambda q, f, pr: self.weights.map(
                    lambda p, f, pr: self.weights.call(p, observation_latents, f, pr), q, f, pr, rows=rows),
                ep, feats, proprio)

    def _rollout_from(self, params: dict[str, Tensor], z_hist: Tensor, a_hist: Tensor | None,
                      ids: list[int]) -> Callable[[Tensor], Tensor]:
        dp = {k: params[k] for k in self.dyn_keys}
        if not dp:  # the dynamics never adapt (norm-only, encoder-only sets): the base model's planning path
            with eval_mode(self.model):
                return self.model.rollout_from(z_hist, a_hist)
        if not any(self.updates[e] for e in ids) or not self.model.predictor.rope:
            return lambda actions: self._rollout(params, z_hist, a_hist, actions, ids)
        blocks = self.model.predictor.blocks
        own = [i for i in range(len(blocks)) if any(k.startswith(f"predictor.blocks.{i}.attn.qkv.") for k in dp)]
        folded: dict[tuple[int, bool], tuple] = {}

        def fold(p: dict[str, Tensor], positions: int) -> list[Tensor]:  # [W_i, b_i, ...] of the adapted blocks
            return self.weights.call(p, lambda m: [t for i in own for t in
                                                   m.predictor.blocks[i].attn.position_weights(positions)])

        def roll(actions: Tensor) -> Tensor:
            positions = z_hist.shape[1] + actions.shape[1] - 1
            mine = bool(own) and actions.shape[0] >= FOLD_MIN_ROWS * len(ids)
            if (positions, mine) not in folded:  # shared blocks: base weights once; adapted: (E, positions, ...)
                with eval_mode(self.model):
                    folded[positions, mine] = (self.model.predictor.position_weights(positions), own,
                                               self.weights.map(lambda p: fold(p, positions), dp) if mine else [])
            return self._rollout(params, z_hist, a_hist, actions, ids, folded[positions, mine])
        return roll

    def _rollout(self, params: dict[str, Tensor], z_hist: Tensor, a_hist: Tensor | None, actions: Tensor,
                 ids: list[int], qkv_at: tuple | None = None) -> Tensor:
        """Per-episode rollout. ``qkv_at`` (from :meth:`_rollout_from`): the folded position weights of every block
        (shared), the blocks whose qkv adapts, and those blocks' per-episode folded weights (which replace the
        shared ones: passed through ``vmap``, while the shared ones stay one product over all rows; none: those
        blocks rotate each frame)."""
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
        shared, own, per_episode = qkv_at or (None, [], [])

        def fn(p: dict[str, Tensor], zh: Tensor, ah: Tensor, ac: Tensor, *pw: Tensor) -> Tensor:
            pairs = None if shared is None else list(shared)
            for j, i in enumerate(own):  # without per-episode folded weights these blocks rotate each frame
                pairs[i] = (pw[2 * j], pw[2 * j + 1]) if pw else None
            return self.weights.call(p, lambda m, *a: m.rollout_from(a[0], a[1], fold_positions=False,
                                                                      qkv_at=pairs)(a[2]), zh, ah, ac)
        base = lambda zh, ah, ac, *pw: self.model.rollout(  # noqa: E731
            zh.flatten(0, 1), ah.flatten(0, 1), ac.flatten(0, 1)).reshape(*ac.shape[:2], H + 1, -1)
        with eval_mode(self.model):
            out = self._by_episode(ids, base, lambda q, *d: self.weights.map(fn, q, *d, rows=N),
                                   dp, zh, ah, actions.reshape(E, N, H, A), *per_episode)
        return out.reshape(B, H + 1, -1)

    # -- adaptation
    def _push(self, e: int, tr: dict) -> None:
        """Add a transition to episode e's buffer (trunk features unless the trunk adapts)."""
        pix = np.stack(tr["pixels"])  # frames when the trunk or its statistics adapt, else trunk features
        x = torch.from_numpy(pix) if self.trunk_adapted or self.norms is not None else self.features(pix)
        self.buffers[e].push(x, torch.as_tensor(np.stack(tr["proprio"]), dtype=torch.float32),
                             torch.as_tensor(tr["action"], dtype=torch.float32).reshape(-1))
        self.count[e] += 1

    def observe(self, episode_ids: list[int], transitions: list[dict]) -> list[dict]:
        """Buffer each episode's executed transition, adapt its weights; one record per episode."""
        t0 = time.perf_counter()
        recs: dict[int, dict] = {}
        with torch.no_grad(), eval_mode(self.model):
            self.weights.layout(episode_ids)
            if not self.trunk_adapted and self.norms is None:  # one trunk call for every episode's new frames
                self.features(np.stack([np.stack(tr["pixels"]) for tr in transitions]))
            for e, tr in zip(episode_ids, transitions):
                self._push(e, tr)
            groups: dict[tuple, list[int]] = {}
            moves = (self.cfg.steps > 0 and bool(self.params)) or self.cfg.preset == "norm-only"
            for e in episode_ids:  # equal buffer shapes (episodes run in lockstep) share one vmapped call
                adapt = moves and self.count[e] % self.cfg.every == 0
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
        idx = torch.as_tensor([self.weights.rows.index(e) for e in ids], device=dev)
        if ids != self.weights.rows:  # a subset (episodes whose buffers differ in shape): work on a copy
            params = {k: v.index_select(0, idx) for k, v in params.items()}
        x, p, a = (torch.stack(t).to(dev) for t in zip(*(self.buffers[e].segments() for e in ids)))
        if self.norms is not None:  # train norm: each episode's buffer frames under their own batch statistics
            frames = x
            with stream_statistics(self.model.encoder, None, groups=len(ids), blocks=cfg.norm_blocks) as stats:
                x = self.model.trunk_features(frames)
            div = self.norms.divergence(stats)
            follow = self.norms.follows(div)
            held = (~follow).nonzero()[:, 0].tolist()
            if held:  # below the statistics gate: those episodes' loss sees their own running statistics
                per = frames.shape[1] * frames.shape[2]
                rows = self.norms.rows([ids[i] for i in held for _ in range(per)])
                with stream_statistics(self.model.encoder, rows, blocks=cfg.norm_blocks):
                    x[held] = self.model.trunk_features(frames[held].flatten(0, 2)).reshape(len(held), *x.shape[1:])
        cached, rows = not self.trunk_adapted, x.shape[1] * x.shape[2]
        terms = lambda q, x, p, a: self.weights.call(q, loss_terms, x, p, a, cfg.stop_grad, cached)  # noqa: E731
        skipped = torch.zeros(len(ids), dtype=torch.bool)
        gated = torch.zeros(len(ids), dtype=torch.bool)
        check = not adapt or cfg.gate > 0 or not params  # without a gate the first gradient call gives it
        before = after = self.weights.map(terms, params, x, p, a, rows=rows, batched=cached) if check else None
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
                with eval_mode(self.model.predictor, train=self.dropout):  # the reference's dropout (train norm)
                    grads, out = self.weights.map(grad_and_value(terms, has_aux=True), sub, xs, ps, as_,
                                                  rows=rows, batched=cached)
                before = out if before is None else before  # (gate 0: every row is in `use`)
                ok = torch.isfinite(out[0]).cpu()
                for g in grads.values():
                    ok &= torch.isfinite(g.flatten(1).sum(1)).cpu()
                bad |= ~ok & live
                optimizer_step(sub, grads, self.lrs, ok & live, u + 1, state, decay, cfg.optimizer, cfg.steps,
                               self._scratch)
            after = self.weights.map(terms, sub, xs, ps, as_, rows=rows, batched=cached)
            skipped[use] = bad
            if not whole:  # (in the whole batch, held-back rows' weights did not move: after == before there)
                for k, v in sub.items():
                    params[k].index_copy_(0, ud, v)
                after = index_copy_tree(before, ud, after)
            if params is not self.params:  # write the copies back
                for k, v in params.items():
                    self.params[k].index_copy_(0, idx, v)
        moved = [False] * len(ids)
        if self.norms is not None and adapt:  # the running statistics follow (once per train-mode forward)
            moved, finite = self.norms.update(ids, stats, times=cfg.steps if params and cfg.steps else 1,
                                              follow=follow)
            if not params:  # norm-only: the statistics are the update (non-finite: skipped; below the gate: gated)
                skipped |= ~torch.tensor(finite)
                gated |= ~torch.tensor(moved) & torch.tensor(finite)
        change = [math.hypot(*(torch.linalg.vector_norm(torch.sub(v[i], self.init[k], out=self._scratch(k + "/1", v[i])))
                               .item() for k, v in params.items())) for i in range(len(ids))]  # no fresh temporaries
        recs = {}
        for i, e in enumerate(ids):
            self.skips[e] += int(skipped[i])
            self.updates[e] += int(adapt and not bool(skipped[i] or gated[i]))
            self.buffers[e].rescore(after[1][0][i].tolist())  # hard buffer: re-scored after the update
            recs[e] = {"loss_before": float(before[0][i]), "loss_after": float(after[0][i]),
                       "new_loss_before": float(before[1][1][i]), "skipped": bool(skipped[i]),
                       "skips": self.skips[e], "gated": bool(gated[i]),
                       "updated": adapt and not bool(skipped[i] or gated[i]),
                       "param_change": float(change[i]), "buffer": len(self.buffers[e])}
            if self.norms is not None:
                recs[e]["norm_moved"] = bool(moved[i])
                recs[e]["norm_divergence"] = round(float(div[i]), 4)
        return recs

    def start(self, episode_ids: list[int], frames: list[Any]) -> None:
        """Before the first plan (``norm_init``): move each episode's statistics toward those of its first
        frames (the first observation and the goal frame, (F, H, W, 3) uint8 per episode)."""
        if self.norms is None or not self.cfg.norm_init:
            return
        x = torch.as_tensor(np.stack([np.asarray(f) for f in frames]), device=self.model.proprio_mean.device)
        with torch.no_grad(), eval_mode(self.model), stream_statistics(
                self.model.encoder, None, groups=len(episode_ids), blocks=self.cfg.norm_blocks) as stats:
            self.model.trunk_features(x)
        self.norms.update(list(episode_ids), stats)


def make_adapter_factory(cfg: AdaptConfig) -> Callable[[nn.Module, int], Adapter] | None:
    """``adapter_factory(model, n_episodes)`` for evaluation.iterate_evaluation (None for frozen).

    The config is validated here, before any episode runs.
    """
    cfg.validate()
    if cfg.preset == "frozen":
        return None
    return lambda model, n_episodes: Adapter(model, n_episodes, cfg)
