"""The JEPA latent world model: image encoder, proprio/action encoders, frame-causal predictor.

One frame = one token ``[visual (D) | proprio emb (P) | action emb (A)]``. The predictor reads up to
``history`` tokens and, at every position t, predicts the *observation* part ``[visual | proprio]`` of
frame t+1 (the action part of the next token comes from the next action, so it is never predicted).
Planners work in normalised action space: ``predict``/``rollout`` take normalised actions, and
``normalize_actions``/``denormalize_actions`` convert to and from env units.

The file reads top to bottom in model order (encoder, proprio/action encoders, world model, decoder),
nanoGPT style; the config and its presets are :mod:`.model_config` (re-exported here), the predictor
(attention, blocks, position schemes) :mod:`.transformer`.
The training loss and its terms are in :mod:`adajepa_mini.objectives`.
"""
from __future__ import annotations

import math
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from .model_config import MODEL_PRESETS, ModelConfig, model_preset  # noqa: F401
from .transformer import Predictor


# --- encoder

def _norm2d(kind: str, c: int) -> nn.Module:
    if kind not in ("batch", "group"):
        raise ValueError(f"unknown norm {kind!r}: use 'batch' or 'group'")
    return nn.BatchNorm2d(c) if kind == "batch" else nn.GroupNorm(min(8, c), c)


class ResBlock(nn.Module):
    """conv-norm-ReLU-conv3x3-norm plus a strided shortcut, then ReLU.

    Stride 1 or 2: conv1 is 3x3 with that stride. Stride 4 (the cheap 64 -> 16 px input block):
    conv1 is a 4x4 stride-4 patchify conv (every pixel seen once; ~30% faster training than two
    stride-2 3x3 convs, whose backward is slow in oneDNN). The shortcut is AvgPool(stride) + 1x1
    conv + norm (the ResNet-D form of a strided 1x1 conv: no aliasing, and it avoids a torch 2.13
    CPU segfault in the backward of strided 1x1 convs on channels_last inputs with few channels).
    """

    def __init__(self, cin: int, cout: int, stride: int, norm: str):
        super().__init__()
        if stride not in (1, 2, 4):
            raise ValueError(f"block stride must be 1, 2 or 4, got {stride}")
        k, pad = (4, 0) if stride == 4 else (3, 1)
        self.conv1 = nn.Conv2d(cin, cout, k, stride, pad, bias=False)
        self.norm1 = _norm2d(norm, cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = _norm2d(norm, cout)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            pool = nn.AvgPool2d(stride) if stride > 1 else nn.Identity()
            self.shortcut = nn.Sequential(pool, nn.Conv2d(cin, cout, 1, bias=False), _norm2d(norm, cout))

    def forward(self, x: Tensor) -> Tensor:
        y = self.norm2(self.conv2(F.relu(self.norm1(self.conv1(x)), inplace=True)))
        return F.relu(y + self.shortcut(x), inplace=True)


class Encoder(nn.Module):
    """Images (N, 3, H, W) in [-1, 1] -> visual latents (N, D).

    Five strided residual blocks ``rb1..rb5``, ``pool`` (Identity + flatten, or global average), and
    ``proj`` = Linear -> GELU -> Linear -> LayerNorm. Norm choice: BatchNorm2d by default, the faster
    option on CPU. In eval mode BatchNorm is a fixed per-channel affine map; its running statistics are
    also what a visual shift breaks, and a few frames re-estimate them (a 64 px frame pools 4,096
    positions per channel at rb1): ``AdaptConfig.norm_mode="train"`` lets them follow the test stream per
    episode. GroupNorm ("group") is batch-independent, at a CPU cost (see benchmarks/train_speed.py).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if len(cfg.channels) != 5 or len(cfg.strides) != 5:
            raise ValueError("channels and strides need 5 entries (rb1..rb5)")
        cins = (3,) + tuple(cfg.channels[:-1])
        for i, (cin, cout, s) in enumerate(zip(cins, cfg.channels, cfg.strides)):
            self.add_module(f"rb{i + 1}", ResBlock(cin, cout, s, cfg.norm))
        side = cfg.image_size // math.prod(cfg.strides)
        if side < 1 or side * math.prod(cfg.strides) != cfg.image_size:
            raise ValueError(f"image_size {cfg.image_size} is not divisible by total stride")
        if cfg.pool not in ("none", "avg"):
            raise ValueError(f"unknown pool {cfg.pool!r}: use 'none' or 'avg'")
        self.pool = nn.Identity() if cfg.pool == "none" else nn.AdaptiveAvgPool2d(1)
        self.feature_dim = feat = cfg.channels[-1] * (side * side if cfg.pool == "none" else 1)
        self.proj = nn.Sequential(nn.Linear(feat, cfg.proj_hidden), nn.GELU(),
                                  nn.Linear(cfg.proj_hidden, cfg.visual_dim), nn.LayerNorm(cfg.visual_dim))

    def trunk(self, x: Tensor) -> Tensor:
        """rb1..rb5 + pool, flattened: (N, 3, H, W) -> (N, feature_dim). Cacheable when only proj adapts."""
        x = x.contiguous(memory_format=torch.channels_last)  # 1.8x faster convs on CPU
        for i in range(1, 6):
            x = getattr(self, f"rb{i}")(x)
        return self.pool(x).flatten(1)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(self.trunk(x))


class ProprioEncoder(nn.Module):
    """Normalised proprio (..., 4) -> (..., proprio_emb): Linear + LayerNorm."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.linear = nn.Linear(cfg.proprio_dim_in, cfg.proprio_emb)
        self.norm = nn.LayerNorm(cfg.proprio_emb)

    def forward(self, p: Tensor) -> Tensor:
        return self.norm(self.linear(p))


class ActionEncoder(nn.Module):
    """Normalised actions (..., 10) -> (..., action_emb): one Linear."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.linear = nn.Linear(cfg.action_dim_in, cfg.action_emb)

    def forward(self, a: Tensor) -> Tensor:
        return self.linear(a)


# --- world model

class WorldModel(nn.Module):
    """Encoder + proprio/action encoders + predictor, with input normalisation buffers."""

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        self.encoder = Encoder(cfg)
        self.proprio_encoder = ProprioEncoder(cfg)
        self.action_encoder = ActionEncoder(cfg)
        self.predictor = Predictor(cfg)
        self.register_buffer("proprio_mean", torch.zeros(cfg.proprio_dim_in))
        self.register_buffer("proprio_std", torch.ones(cfg.proprio_dim_in))
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim_in))
        self.register_buffer("action_std", torch.ones(cfg.action_dim_in))

    @property
    def obs_dim(self) -> int:
        return self.cfg.obs_dim

    @property
    def visual_dim(self) -> int:
        return self.cfg.visual_dim

    @property
    def action_dim(self) -> int:
        """Size of one model-step action (the env actions of a frameskip chunk, concatenated)."""
        return self.cfg.action_dim_in

    def set_normalization(self, proprio_mean, proprio_std, action_mean, action_std) -> None:
        """Copy data statistics (array-likes of size 4, 4, 10, 10) into the buffers."""
        for buf, v in zip((self.proprio_mean, self.proprio_std, self.action_mean, self.action_std),
                          (proprio_mean, proprio_std, action_mean, action_std)):
            buf.copy_(torch.as_tensor(v, dtype=buf.dtype).reshape(buf.shape))

    # -- inputs
    def normalize_actions(self, a_raw: Tensor) -> Tensor:
        return (a_raw - self.action_mean) / self.action_std

    def denormalize_actions(self, a_norm: Tensor) -> Tensor:
        return a_norm * self.action_std + self.action_mean

    def trunk_features(self, pixels: Tensor) -> Tensor:
        """Images -> encoder features before ``encoder.proj``, (..., feature_dim).

        Images are uint8 (..., H, W, 3) as an env returns them, or float (..., 3, H, W) in [-1, 1]
        (tensors or numpy arrays). Cache these when only the projection head adapts:
        ``encoder.proj(features)`` is the visual latent.
        """
        pixels = torch.as_tensor(pixels, device=self.proprio_mean.device)
        lead, x = pixels.shape[:-3], pixels.reshape(-1, *pixels.shape[-3:])
        if x.dtype == torch.uint8:  # the permuted view is channels_last, as the trunk wants
            x = x.permute(0, 3, 1, 2).float() / 127.5 - 1.0
        return self.encoder.trunk(x.float()).reshape(*lead, -1)

    def encode_visual(self, pixels: Tensor) -> Tensor:
        """Images (see trunk_features) -> visual latents (..., D)."""
        return self.encoder.proj(self.trunk_features(pixels))

    def encode_proprio(self, proprio: Tensor) -> Tensor:
        """Raw proprio (..., 4) -> embedding (..., proprio_emb), normalised with the buffers."""
        p = torch.as_tensor(proprio, device=self.proprio_mean.device).float()
        return self.proprio_encoder((p - self.proprio_mean) / self.proprio_std)

    def encode(self, pixels: Tensor, proprio: Tensor) -> Tensor:
        """Observation latents (..., obs_dim) = [visual | proprio emb]."""
        return torch.cat([self.encode_visual(pixels), self.encode_proprio(proprio)], dim=-1)

    # -- dynamics
    def predict(self, z: Tensor, actions: Tensor, last_only: bool = False) -> Tensor:
        """z (B, T, obs_dim), normalised actions (B, T, 10) -> predicted z[t+1] at every t (B, T, obs_dim).

        last_only: only the last position, (B, 1, obs_dim), ~25% cheaper (used by rollout).
        """
        out = self.predictor(torch.cat([z, self.action_encoder(actions)], dim=-1), last_only)
        if self.cfg.predict_delta:
            out = out + (z[:, -1:] if last_only else z)
        return out

    def rollout(self, z_hist: Tensor, a_hist: Tensor | None, actions: Tensor) -> Tensor:
        """Autoregressive imagination: returns [current latent, z_1 .. z_H] as (B, H+1, obs_dim).

        z_hist (B0, h, obs_dim), 1 <= h <= history, current frame last; a_hist (B0, h-1, 10) the
        executed normalised actions between them (None or empty when h = 1); actions (B, H, 10)
        planned normalised actions. B0 must be 1 (broadcast) or divide B: history row e serves rows
        e*N .. e*N+N-1 with N = B // B0 (episode-major stacking, B = E*N).
        """
        return self.rollout_from(z_hist, a_hist, fold_positions=False)(actions)

    def rollout_from(self, z_hist: Tensor, a_hist: Tensor | None, fold_positions: bool = True,
                     qkv_at: list[tuple[Tensor, Tensor]] | None = None) -> Callable[[Tensor], Tensor]:
        """``actions -> rollout(z_hist, a_hist, actions)``, with the work that does not depend on the actions
        done once: a planner rolls out many action sequences from one state. A rope predictor passes the
        executed history frames here, once per history row, and with ``fold_positions`` folds its rotations
        into position weights on the first call of each horizon (this pays over many calls; one rollout
        rotates each frame instead), or uses the given ``qkv_at`` (``predictor.position_weights`` for at least
        h + H - 1 positions: the adapter folds each episode's weights once per planning call). A sliding
        absolute window re-runs the whole window every step."""
        B0, h, _ = z_hist.shape
        if a_hist is None:
            a_hist = z_hist.new_zeros(B0, 0, self.cfg.action_dim_in)
        if not 1 <= h <= self.cfg.history or a_hist.shape[:2] != (B0, h - 1):
            raise ValueError(f"bad rollout shapes: z_hist {tuple(z_hist.shape)} (h <= {self.cfg.history}), "
                             f"a_hist {tuple(a_hist.shape)} (need ({B0}, {h - 1}, ...))")
        caches, folded = None, {}
        if self.predictor.rope and h > 1:
            _, caches = self.predictor.extend(torch.cat([z_hist[:, :-1], self.action_encoder(a_hist)], -1), None)

        def roll(actions: Tensor) -> Tensor:
            B, H, _ = actions.shape
            if B % B0:
                raise ValueError(f"bad rollout shapes: {B} action rows for {B0} history rows (need a multiple)")
            if not self.predictor.rope:
                return self._window_rollout(_rows(z_hist, B), _rows(a_hist, B), actions)
            if H not in folded:
                folded[H] = qkv_at or (self.predictor.position_weights(h + H - 1) if fold_positions else None)
            rows = None if caches is None else [(_rows(kv, B), pos) for kv, pos in caches]
            return self._cached_rollout(_rows(z_hist[:, -1:], B), rows, folded[H], actions)
        return roll

    def _window_rollout(self, z_hist: Tensor, a_hist: Tensor, actions: Tensor) -> Tensor:
        """Rollout of an absolute-position predictor: every step re-runs the last <= history frames."""
        H = actions.shape[1]
        zw, aw = z_hist, torch.cat([a_hist, actions[:, :1]], dim=1)
        out = [z_hist[:, -1]]
        for k in range(H):
            nxt = self.predict(zw, aw, last_only=True)[:, -1]
            out.append(nxt)
            if k + 1 < H:
                zw = torch.cat([zw, nxt[:, None]], dim=1)[:, -self.cfg.history:]
                aw = torch.cat([aw, actions[:, k + 1: k + 2]], dim=1)[:, -self.cfg.history:]
        return torch.stack(out, dim=1)

    def _cached_rollout(self, z: Tensor, caches: list | None, qkv_at: list | None, actions: Tensor) -> Tensor:
        """Rollout of a rope predictor from the current latents z (B, 1, obs_dim) after the cached history
        frames: each planned step passes one frame."""
        emb = self.action_encoder(actions)
        out = [z[:, 0]]
        for k in range(actions.shape[1]):
            pred, caches = self.predictor.extend(torch.cat([z, emb[:, k:k + 1]], -1), caches, qkv_at)
            z = pred + z if self.cfg.predict_delta else pred
            out.append(z[:, 0])
        return torch.stack(out, dim=1)

    def sequence_loss(self, z: Tensor, actions: Tensor, stop_grad: bool = True) -> Tensor:
        """Teacher-forced one-step MSE on z (B, L, obs_dim), L >= 2, with actions (B, L-1, 10).

        Sliding windows of h = min(history, L-1) frames starting at 0 .. L-1-h, batched into one
        predictor call (a rope predictor: the whole sequence in one pass, its attention slides itself);
        every position predicts the next frame; targets detached when stop_grad.
        """
        B, L, C = z.shape
        if L < 2 or actions.shape[:2] != (B, L - 1):
            raise ValueError(f"need z (B, L>=2, C), actions (B, L-1, A); got {z.shape}, {actions.shape}")
        h = min(self.cfg.history, L - 1)
        target = z.detach() if stop_grad else z
        if self.predictor.rope:  # the sliding window is the model's own: one pass over the whole sequence
            return F.mse_loss(self.predict(z[:, :L - 1], actions), target[:, 1:])
        # (B, n, ., h) windows -> (B * n, h, .), n = L - h window starts
        zin, ain, tgt = (t.unfold(1, h, 1).transpose(2, 3).reshape(B * (L - h), h, -1)
                         for t in (z[:, :L - 1], actions, target[:, 1:]))
        return F.mse_loss(self.predict(zin, ain), tgt)


def _rows(x: Tensor, n: int) -> Tensor:
    """Repeat each of x's B0 rows n // B0 times in place (episode-major: row e serves rows e*N .. e*N+N-1)."""
    if x.shape[0] == n:
        return x
    return x.expand(n, *x.shape[1:]) if x.shape[0] == 1 else x.repeat_interleave(n // x.shape[0], 0)


# --- decoder

class Decoder(nn.Module):
    """Visual latent (..., D) -> image (..., 3, S, S) in [-1, 1]; trained on detached latents."""

    def __init__(self, cfg: ModelConfig, width: int = 128):
        super().__init__()
        self.width = width
        ups, c, side = [], width, 4
        while side < cfg.image_size:
            cn = max(c // 2, 16)
            ups += [nn.ConvTranspose2d(c, cn, 4, 2, 1), nn.GELU()]
            c, side = cn, side * 2
        if side != cfg.image_size:
            raise ValueError("decoder needs image_size = 4 * 2^k")
        self.fc = nn.Linear(cfg.visual_dim, width * 16)
        self.up = nn.Sequential(*ups)
        self.out = nn.Conv2d(c, 3, 3, 1, 1)

    def forward(self, z: Tensor) -> Tensor:
        lead = z.shape[:-1]
        x = F.gelu(self.fc(z.reshape(-1, z.shape[-1]))).view(-1, self.width, 4, 4)
        x = torch.tanh(self.out(self.up(x)))
        return x.reshape(*lead, *x.shape[1:])


def to_uint8_image(x: Tensor) -> Tensor:
    """Float images (..., 3, H, W) in [-1, 1] -> uint8 (..., H, W, 3) on the CPU."""
    x = ((x.detach().float().clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8)
    return x.movedim(-3, -1).cpu()


# --- helpers

def parameter_groups(model: WorldModel) -> dict[str, list[nn.Parameter]]:
    """Parameters by optimiser group: "encoder", "predictor", "action_proprio"."""
    return {
        "encoder": list(model.encoder.parameters()),
        "predictor": list(model.predictor.parameters()),
        "action_proprio": list(model.action_encoder.parameters()) + list(model.proprio_encoder.parameters()),
    }


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (optionally only those with requires_grad)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)
