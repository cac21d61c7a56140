"""The frame-causal transformer predictor of :mod:`adajepa_mini.model`: attention, blocks, and its two position
schemes (the paper's learned absolute positions, or rotary positions with a sliding window and a key/value
cache for rollouts).

One frame is one token; the predictor maps tokens (B, T, token_dim) to the predicted next observation
latents (B, T, obs_dim). :class:`Predictor` is built from a :class:`~adajepa_mini.model_config.ModelConfig`.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from .model_config import ModelConfig

POSITIONS = ("absolute", "rope")
"""``ModelConfig.positions``: the paper's learned absolute embedding, or rotary with a sliding window"""
ROPE_BASE = 10000.0


KVCache = tuple[Tensor, int]
"""one attention layer's cached keys and values (B, S, 2, heads, head_dim) (index 0 keys, 1 values),
S <= window - 1, and the position of the next frame"""


def rotary_table(positions: int, dim: int) -> Tensor:
    """(positions, 2, dim // 2) complex rotations of frame positions 0 .. positions-1 for queries (index 0,
    with attention's 1 / sqrt(dim) folded in) and keys (index 1): feature pair i of position t turns by the
    angle t * ROPE_BASE ** (-2i / dim)."""
    freqs = ROPE_BASE ** (-torch.arange(0, dim, 2, dtype=torch.float64) / dim)
    angle = torch.arange(positions, dtype=torch.float64)[:, None] * freqs
    turn = torch.polar(torch.ones_like(angle), angle)
    return torch.stack([turn * dim ** -0.5, turn], dim=1).to(torch.complex64)


def rotate(qk: Tensor, table: Tensor, start: int) -> Tensor:
    """Rotary position embedding of queries and keys (B, T, 2, heads, d) at positions start .. start + T - 1
    (adjacent features form the rotated pairs; the queries come out scaled by 1 / sqrt(d))."""
    T = qk.shape[1]
    if start + T > table.shape[0]:
        raise ValueError(f"frame position {start + T - 1} is past the rotary table's {table.shape[0]} positions")
    pairs = torch.view_as_complex(qk.float().unflatten(-1, (-1, 2)))
    return torch.view_as_real(pairs * table[start:start + T, :, None]).flatten(-2).to(qk.dtype)


def window_mask(queries: int, keys: int, window: int, device: torch.device) -> Tensor:
    """Boolean (queries, keys) mask of the last ``queries`` of ``keys`` frames: each sees itself and the
    ``window - 1`` frames before it."""
    qpos = torch.arange(keys - queries, keys, device=device)[:, None]
    kpos = torch.arange(keys, device=device)[None]
    return (kpos <= qpos) & (kpos > qpos - window)


MAX_POSITIONS = 256
"""frame positions a rope predictor can address in one pass or cached rollout"""


class CausalSelfAttention(nn.Module):
    """Multi-head self-attention over frames with a causal mask (one token per frame).

    ``window`` set (rotary positions): queries and keys are rotated by their frame position and each frame
    attends to the ``window`` frames up to itself; :meth:`extend` appends frames to a key/value cache.
    """

    def __init__(self, dim: int, heads: int, dropout: float, window: int | None = None):
        super().__init__()
        if dim % heads:
            raise ValueError(f"token dim {dim} not divisible by heads {heads}")
        self.heads, self.dropout, self.window = heads, dropout, window
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        if window is not None:  # derived from the config: not saved with the weights
            self.register_buffer("rotary", rotary_table(MAX_POSITIONS, dim // heads), persistent=False)

    def _qkv(self, x: Tensor, start: int) -> tuple[Tensor, Tensor, Tensor]:
        """Queries, keys and values of frames (B, T, C) at positions start ..: each (B, heads, T, d), or with
        rotary positions (B, T, heads, d) (the layout a cache step works in without copies)."""
        B, T, C = x.shape
        qkv = self.qkv(x).view(B, T, 3, self.heads, C // self.heads)
        if self.window is None:
            q, k, v = qkv.permute(2, 0, 3, 1, 4)
            return q, k, v
        qk = rotate(qkv[:, :, :2], self.rotary, start)                    # (B, T, 2, heads, d)
        return qk[:, :, 0], qk[:, :, 1], qkv[:, :, 2]

    def _attend(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """The last q.shape[2] of k.shape[2] frames attend; (B, heads, Tq, d) -> (B, Tq, C)."""
        Tq, Tk = q.shape[2], k.shape[2]
        window = self.window or Tk
        mask = None if Tk <= window else window_mask(Tq, Tk, window, q.device)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=mask is None and Tq > 1,
                                           dropout_p=self.dropout * self.training,
                                           scale=None if self.window is None else 1.0)  # rope: scaled queries
        return y.transpose(1, 2).reshape(q.shape[0], Tq, -1)

    def forward(self, x: Tensor, last_only: bool = False) -> Tensor:
        """(B, T, C) -> (B, T, C), or (B, 1, C) for the last query only (which sees every key in its window)."""
        q, k, v = self._qkv(x, 0)
        if self.window is not None:
            q, k, v = (t.transpose(1, 2) for t in (q, k, v))
        if last_only:
            q = q[:, :, -1:]
        return self.out(self._attend(q, k, v))

    def position_weights(self, positions: int) -> tuple[Tensor, Tensor]:
        """``qkv``'s weight (positions, 3C, C) and bias (positions, 3C) with the rotation of each frame position
        0 .. positions-1 folded in (rotating an output pair is a linear map): one frame's rotated queries (scaled)
        and keys then come from one matrix product, with no rotation ops (see :meth:`extend`)."""
        if positions > self.rotary.shape[0]:
            raise ValueError(f"{positions} positions asked, the rotary table has {self.rotary.shape[0]}")
        C = self.qkv.in_features
        half = C // self.heads // 2
        turn = self.rotary[:positions]                                      # (P, 2, d / 2)

        def fold(t: Tensor) -> Tensor:                                      # (3C, *rest) -> (P, 3C, *rest)
            rest = t.shape[1:]
            qk = t[:2 * C].reshape(2, self.heads, half, 2, *rest)
            re, im = qk[:, :, :, 0], qk[:, :, :, 1]                         # feature pairs (2i, 2i + 1)
            shape = (positions, 2, 1, half, *([1] * len(rest)))
            cos, sin = turn.real.reshape(shape), turn.imag.reshape(shape)
            rot = torch.stack([re * cos - im * sin, re * sin + im * cos], dim=4).reshape(positions, 2 * C, *rest)
            return torch.cat([rot, t[2 * C:].expand(positions, *t[2 * C:].shape)], dim=1)
        return fold(self.qkv.weight), fold(self.qkv.bias)

    def extend(self, x: Tensor, cache: KVCache | None,
               qkv_at: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, KVCache]:
        """Append frames (B, T, C) after the cached ones (rotary only): their outputs and the new cache.

        ``qkv_at``: :meth:`position_weights` (same values, fewer ops) for one-frame steps."""
        if self.window is None:
            raise ValueError("a key/value cache needs rotary positions (positions='rope')")
        B, T, C = x.shape
        start = 0 if cache is None else cache[1]
        if qkv_at is not None and T == 1:
            if start >= qkv_at[0].shape[0]:
                raise ValueError(f"frame position {start} is past the {qkv_at[0].shape[0]} position weights given")
            qkv = F.linear(x, qkv_at[0][start], qkv_at[1][start]).view(B, 1, 3, self.heads, C // self.heads)
            q, kv = qkv[:, :, 0], qkv[:, :, 1:]
        else:
            q, k, v = self._qkv(x, start)
            kv = torch.stack([k, v], dim=2)
        if cache is not None:
            kv = torch.cat([cache[0], kv], dim=1)
        k, v = kv[:, :, 0], kv[:, :, 1]
        if T == 1 and not (self.training and self.dropout):
            # one query over <= window keys (a rollout step): a few elementwise ops beat the fused kernel's set-up
            w = (q * k).sum(-1, keepdim=True).softmax(dim=1)
            y = (w * v).sum(1).reshape(B, 1, C)
        else:
            y = self._attend(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
        keep = self.window - 1
        return self.out(y), (kv[:, -keep:], start + T)


class Block(nn.Module):
    """Pre-LN transformer block: x + attn(norm1(x)), then x + mlp(norm2(x))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float, window: int | None = None):
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim)
        self.attn = CausalSelfAttention(dim, heads, dropout, window)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, last_only: bool = False) -> Tensor:
        a = self.drop(self.attn(self.norm1(x), last_only))
        x = (x[:, -1:] if last_only else x) + a
        return x + self.drop(self.mlp(self.norm2(x)))

    def extend(self, x: Tensor, cache: KVCache | None,
               qkv_at: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, KVCache]:
        """:meth:`forward` of new frames after cached ones (see CausalSelfAttention.extend)."""
        a, cache = self.attn.extend(self.norm1(x), cache, qkv_at)
        x = x + (self.drop(a) if self.training else a)      # (no Dropout call when it does nothing: the
        h = self.mlp(self.norm2(x))                          # per-call overhead shows at a rollout's sizes)
        return x + (self.drop(h) if self.training else h), cache


class Predictor(nn.Module):
    """Tokens (B, T, token_dim) -> predicted next observation latents (B, T, obs_dim).

    ``head`` maps the token dim to the observation dim only (visual + proprio): action dims are
    never predicted. Position t only attends to positions <= t (frame-causal). Two position schemes:

    - ``absolute`` (the paper's): a learned embedding counted from the window start, T <= history. A window
      of h < history frames predicts exactly like the first h positions of a full training window, but every
      rollout step re-runs the whole window, as each frame changes position when it slides.
    - ``rope``: rotary queries and keys, and in every block each frame attends to the ``history`` frames up to
      itself (a sliding window, any T). A frame's keys and values then never change once computed, so a
      rollout keeps them in a cache and passes each new frame once (:meth:`extend`): about 2.3x fewer
      FLOPs per CEM replan at history 3. Through two blocks a prediction sees 5 frames back, so such a model
      trains on longer windows (see ``TrainConfig.window``).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.positions not in POSITIONS:
            raise ValueError(f"unknown positions {cfg.positions!r}; valid: {', '.join(POSITIONS)}")
        dim = cfg.token_dim
        self.history, self.rope = cfg.history, cfg.positions == "rope"
        window = cfg.history if self.rope else None
        if not self.rope:
            self.pos_embed = nn.Parameter(torch.zeros(1, cfg.history, dim))
        self.blocks = nn.ModuleList(Block(dim, cfg.heads, cfg.mlp_ratio, cfg.dropout, window)
                                    for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, cfg.obs_dim)
        self.apply(self._init)
        if not self.rope:
            nn.init.trunc_normal_(self.pos_embed, std=0.02)

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)

    def forward(self, tokens: Tensor, last_only: bool = False) -> Tensor:
        """last_only: return only the last position (B, 1, obs_dim); its final block skips the rest."""
        T = tokens.shape[1]
        if self.rope:
            x = tokens
        elif T > self.history:
            raise ValueError(f"{T} frames given, predictor history is {self.history}")
        else:
            x = tokens + self.pos_embed[:, :T]
        for i, block in enumerate(self.blocks):
            x = block(x, last_only and i == len(self.blocks) - 1)
        return self.head(self.norm(x))

    def position_weights(self, positions: int) -> list[tuple[Tensor, Tensor]]:
        """Rope only: every block's :meth:`CausalSelfAttention.position_weights` (pass them to :meth:`extend`)."""
        return [block.attn.position_weights(positions) for block in self.blocks]

    def extend(self, tokens: Tensor, caches: list[KVCache] | None,
               qkv_at: list[tuple[Tensor, Tensor]] | None = None) -> tuple[Tensor, list[KVCache]]:
        """Rope only: predictions (B, T, obs_dim) for new frames after the cached ones, and the new caches
        (one per block; None: no frames yet). ``qkv_at``: :meth:`position_weights`, for one-frame steps."""
        x, new = tokens, []
        n = len(self.blocks)
        for block, cache, at in zip(self.blocks, caches or [None] * n, qkv_at or [None] * n):
            x, c = block.extend(x, cache, at)
            new.append(c)
        return self.head(self.norm(x)), new
