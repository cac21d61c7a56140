"""The adaptation loss: the training prediction loss (``WorldModel.sequence_loss``) on an episode's buffer, from
frames or from cached trunk features (only ``encoder.proj`` and the proprio encoder run on those)."""
from __future__ import annotations

import torch
import torch.nn as nn
from torch import Tensor


def observation_latents(m: nn.Module, feats: Tensor, proprio: Tensor) -> Tensor:
    """Trunk features + raw proprio -> observation latents (encoder.proj and the proprio encoder)."""
    return torch.cat([m.encoder.proj(feats), m.encode_proprio(proprio)], dim=-1)


def loss_terms(m: nn.Module, x: Tensor, pr: Tensor, a: Tensor, stop_grad: bool, cached: bool):
    """Buffer segments x (S, L, ...) -> (mean loss, (per-segment losses (S,), newest-transition loss))."""
    S, L = x.shape[:2]
    xf, pf = x.flatten(0, 1), pr.flatten(0, 1)
    z = (observation_latents(m, xf, pf) if cached else m.encode(xf, pf)).reshape(S, L, -1)
    loss = m.sequence_loss(z, a, stop_grad)
    seg = torch.stack([m.sequence_loss(z[s:s + 1], a[s:s + 1]) for s in range(S)]) if S > 1 else loss[None]
    return loss, (seg, m.sequence_loss(z[-1:, -2:], a[-1:, -1:]))
