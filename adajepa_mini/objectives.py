"""What the world model is trained to minimise: the JEPA loss and its terms.

``jepa_loss`` = teacher-forced prediction MSE to stop-gradient targets + curvature (temporal
straightening) + variance hinge (anti-collapse), optionally + a VICReg covariance penalty, an auxiliary
pixel reconstruction of each window's first frame and a linear read-out of the block silhouette's pixel
moments (``ShapeHead``). The weights are plain numbers; :class:`adajepa_mini.train.TrainConfig` holds them.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .envs.pushobj import BLOCK_COLOUR
from .model import Decoder, WorldModel

LOSS_WEIGHTS = ("curvature_weight", "variance_weight", "covariance_weight", "reconstruction_weight", "shape_weight")
"""the keyword arguments of :func:`jepa_loss` that weigh its terms (fields of the same name in TrainConfig)"""


# --- latent terms

def curvature(z_visual: Tensor, eps: float = 1e-6) -> Tensor:
    """Temporal straightening: mean of 1 - cos(z[t+1]-z[t], z[t+2]-z[t+1]) over (B, L, D) latents.

    Pairs with a step norm < eps are masked out; 0 when no pair is valid (or L < 3).
    """
    v = z_visual[:, 1:] - z_visual[:, :-1]
    n = v.norm(dim=-1)
    valid = ((n[:, :-1] >= eps) & (n[:, 1:] >= eps)).to(v.dtype)
    cos = (v[:, :-1] * v[:, 1:]).sum(-1) / (n[:, :-1] * n[:, 1:]).clamp_min(eps * eps)
    return ((1.0 - cos) * valid).sum() / valid.sum().clamp_min(1.0)


def latent_std(z: Tensor) -> Tensor:
    """Per-dimension std over all leading dims: (..., C) -> (C,). Near 0 means collapse."""
    return z.reshape(-1, z.shape[-1]).std(dim=0)


def variance_hinge(z: Tensor, eps: float = 1e-4) -> Tensor:
    """Anti-collapse term: mean over dims of relu(1 - std over the batch), z (..., C)."""
    zf = z.reshape(-1, z.shape[-1])
    return F.relu(1.0 - torch.sqrt(zf.var(dim=0) + eps)).mean()


def covariance_penalty(z: Tensor) -> Tensor:
    """VICReg covariance term: squared off-diagonal covariances of (..., D) latents, divided by D."""
    x = z.reshape(-1, z.shape[-1])
    x = x - x.mean(0)
    cov = (x.T @ x) / (len(x) - 1)
    off = cov - torch.diag(torch.diag(cov))
    return (off ** 2).sum() / z.shape[-1]


# --- pixel terms (auxiliary)

MOMENT_ORDERS = (2, 3, 4)


def block_moments(pixels: Tensor, order: int = 3, colour: tuple[int, int, int] = BLOCK_COLOUR,
                  tolerance: int = 20) -> Tensor:
    """uint8 frames (..., S, S, 3) -> (..., 2 + moments): the centroid (x, y) of the pixels within ``tolerance``
    of ``colour``, then their central moments ``mu_pq`` (mean of dx^p dy^q) of every order 2 .. ``order``, by
    order and falling p (mu20, mu11, mu02, mu30, mu21, mu12, mu03, mu40, ...); coordinates in image widths.
    Pure pixel statistics: no simulator state. Order 3 fixes the pose of a shape without rotational
    symmetry or with a 2-fold one; a 4-fold one (+, square) has round 2nd and zero 3rd moments, so its
    angle first shows in order 4."""
    if order not in MOMENT_ORDERS:
        raise ValueError(f"moment order must be one of {MOMENT_ORDERS}, got {order!r}")
    size = pixels.shape[-2]
    mask = ((pixels.int() - torch.tensor(colour, device=pixels.device)).abs() < tolerance).all(-1).float()
    coord = (torch.arange(size, device=pixels.device, dtype=torch.float32) + 0.5) / size
    mass = mask.sum((-2, -1)).clamp_min(1.0)
    cx = (mask * coord).sum((-2, -1)) / mass
    cy = (mask * coord[:, None]).sum((-2, -1)) / mass
    dx, dy = coord - cx[..., None, None], coord[:, None] - cy[..., None, None]
    orders = [(p, n - p) for n in range(2, order + 1) for p in range(n, -1, -1)]
    moments = [(mask * dx ** p * dy ** q).sum((-2, -1)) / mass for p, q in orders]
    return torch.stack([cx, cy, *moments], -1)


class ShapeHead(torch.nn.Module):
    """A linear read-out of the block's silhouette moments (``block_moments``) from a visual latent, with the
    targets standardised by fixed statistics of the training frames (so batches agree on the scale)."""

    def __init__(self, visual_dim: int, frames: np.ndarray | Tensor, order: int = 3):
        super().__init__()
        self.order = order
        targets = block_moments(torch.as_tensor(np.asarray(frames)), order)
        self.register_buffer("mean", targets.mean(0))
        self.register_buffer("std", targets.std(0).clamp_min(1e-8))
        self.linear = torch.nn.Linear(visual_dim, len(self.mean))

    def loss(self, zv: Tensor, pixels: Tensor) -> Tensor:
        """MSE of the read-out of latents (..., visual_dim) to the standardised moments of frames (..., S, S, 3)."""
        return F.mse_loss(self.linear(zv), (block_moments(pixels, self.order) - self.mean) / self.std)


FOREGROUND_WEIGHT = 10.0  # non-white pixels (block, pusher, anchor: ~5% of the image) count this much more


def reconstruction_target(pixels: Tensor) -> tuple[Tensor, Tensor]:
    """uint8 frames (B, S, S, 3) -> targets (B, 3, S, S) in [-1, 1] and foreground weights (B, 1, S, S)."""
    target = pixels.permute(0, 3, 1, 2).float() / 127.5 - 1
    return target, 1 + (FOREGROUND_WEIGHT - 1) * (pixels.amin(-1) < 250).float()[:, None]


def weighted_mse(pred: Tensor, target: Tensor, w: Tensor) -> Tensor:
    """Per-pixel weighted MSE of RGB images (B, 3, S, S); ``w`` (B, 1, S, S) weighs every channel alike."""
    return (w * (pred - target) ** 2).sum() / (w.sum() * 3)


def reconstruction_loss(pred: Tensor, pixels: Tensor) -> Tensor:
    """Pixel MSE of decoded images (B, 3, S, S) in [-1, 1] to uint8 frames (B, S, S, 3), foreground-weighted."""
    return weighted_mse(pred, *reconstruction_target(pixels))


# --- the training loss

def jepa_loss(model: WorldModel, batch: dict[str, Tensor], *, curvature_weight: float, variance_weight: float,
              covariance_weight: float, reconstruction_weight: float, shape_weight: float,
              aux: Decoder | None = None, shape: ShapeHead | None = None) -> dict[str, Tensor]:
    """Prediction MSE to stop-gradient targets + curvature + variance hinge (+ optional covariance,
    auxiliary reconstruction by ``aux`` and shape-moment read-out by ``shape``) on one batch of windows.
    Returns the weighted total (``loss``) and every term."""
    z = model.encode(batch["pixels"], batch["proprio"])                 # (B, 4, obs_dim)
    actions = model.normalize_actions(batch["actions"].to(z.device))
    pred = model.sequence_loss(z, actions, stop_grad=True)
    zv = z[..., :model.visual_dim]
    curv = curvature(zv)
    var = variance_hinge(zv)
    cov = covariance_penalty(zv) if covariance_weight > 0 else zv.new_zeros(())
    loss = pred + curvature_weight * curv + variance_weight * var + covariance_weight * cov
    out = {"loss": loss, "pred": pred, "curvature": curv, "variance": var, "covariance": cov}
    if aux is not None:
        out["reconstruction"] = reconstruction_loss(aux(zv[:, 0]), batch["pixels"][:, 0].to(z.device))
        out["loss"] = out["loss"] + reconstruction_weight * out["reconstruction"]
    if shape is not None:
        out["shape"] = shape.loss(zv, batch["pixels"].to(z.device))
        out["loss"] = out["loss"] + shape_weight * out["shape"]
    return out
