"""How fast does pixel reconstruction teach the latent the block angle? Autoencoder runs with probe curves.

Usage: python experiments/angle_autoencoder.py --data data/pusht --decoder broadcast --size 32 --minutes 12
- the world model's ``Encoder`` (default config) + a decoder, trained on the foreground-weighted
  reconstruction loss alone (no JEPA terms), Adam, batch 64;
- ``--decoder deconv``: the shipped ``Decoder`` (transposed convs from a 4x4 map);
  ``--decoder broadcast``: a spatial-broadcast decoder (the latent tiled over the image with x/y
  coordinate channels, then 3x3 convs: position is a per-pixel comparison, not something to learn);
  ``--decoder moments``: an MLP head predicts the image's projections on Legendre polynomials up to
  ``--order`` (per channel, standardised): a reconstruction with no rendering to learn;
  ``--decoder difference``: the shipped ``Decoder`` from [z_t | z_t+1] draws the difference image
  x_t+1 - x_t of consecutive frames, changed pixels weighted (only what moved, e.g. a rotating block, counts);
  ``--decoder sprite``: analysis by synthesis (``SpriteDecoder``): learned sprites placed and turned by a
  linear read-out of the latent, a pyramid loss; the sprites only move for ``--sprite-warmup`` steps and
  keep fixed one-colour shapes (a half-disc block) for ``--sprite-fixed`` steps; ``--crop sprite`` adds a
  second decoder that draws, from the latent, the 32 px crop of the frame centred where the block sprite
  sits (the block without its position); ``--crop pixels`` centres it on the block-coloured pixels instead
  (a diagnostic: is the position the obstacle?); ``--crop-target moments`` predicts the crop's windowed
  central moments (``crop_moments``) instead of drawing it;
  ``--decoder spatial``: transposed convs from the 8x8 trunk map (each cell draws its own patch); also
  probes the trunk map (flattened and channel-averaged);
- ``--size``: reconstruction target size (64 = full frames, 32 = 2x2 average-pooled);
- every ``--probe-every`` steps: ridge probe R^2 (held-out frames) of block x, y, cos, sin, agent x, y.
``--init CKPT`` starts the encoder from a trained world model's (suffix ``_init``).
Writes experiments/results/angle_autoencoder_<decoder><size or order>[_init][_fixedN][_cropC].json after
every probe.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.data import load_dataset
from adajepa_mini.model import Decoder, Encoder, ModelConfig
from adajepa_mini.probe import ridge_r2
from adajepa_mini.decoder import init_decoder_bias
from adajepa_mini.objectives import FOREGROUND_WEIGHT, block_moments, reconstruction_target, weighted_mse
from adajepa_mini.settings import set_threads
from angle_capacity import RESULTS, features, sample, scores, to_input
from common import report


class BroadcastDecoder(nn.Module):
    """Latent (N, D) -> image (N, 3, S, S): tile the latent, add x/y coordinates, 3x3 convs."""

    def __init__(self, dim: int, size: int, width: int = 48, layers: int = 4):
        super().__init__()
        self.size = size
        self.inp = nn.Linear(dim, width)
        self.coord = nn.Conv2d(2, width, 1)
        self.convs = nn.ModuleList(nn.Conv2d(width, width, 3, 1, 1) for _ in range(layers))
        self.out = nn.Conv2d(width, 3, 3, 1, 1)
        ax = torch.linspace(-1, 1, size)
        self.register_buffer("grid", torch.stack(torch.meshgrid(ax, ax, indexing="xy"))[None], persistent=False)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = F.gelu(self.inp(z)[:, :, None, None] + self.coord(self.grid))
        for conv in self.convs:
            x = F.gelu(conv(x))
        return torch.tanh(self.out(x))


class SpatialDecoder(nn.Module):
    """Trunk map (N, C, 8, 8) -> image (N, 3, 64, 64): three stride-2 transposed convs (each cell draws its patch)."""

    def __init__(self, c: int, width: int = 48):
        super().__init__()
        self.up = nn.Sequential(nn.ConvTranspose2d(c, width, 4, 2, 1), nn.GELU(),
                                nn.ConvTranspose2d(width, 32, 4, 2, 1), nn.GELU(),
                                nn.ConvTranspose2d(32, 16, 4, 2, 1), nn.GELU())
        self.out = nn.Conv2d(16, 3, 3, 1, 1)

    def forward(self, fmap: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.out(self.up(fmap)))


def _disc_logits(px: int, radius: float, half: bool = False) -> torch.Tensor:
    """Alpha logits of a soft disc (optionally only its half y < 0.1: asymmetric, so turning it changes the
    picture at first order and the rotation read-out gets a gradient from the start)."""
    ax = torch.linspace(-1, 1, px)
    d = torch.sqrt(ax[None] ** 2 + ax[:, None] ** 2) - radius
    if half:
        d = torch.maximum(d, (ax[:, None] - 0.1).expand_as(d))
    return (3 - 8 * torch.sigmoid(20 * d))[None]


class SpriteDecoder(nn.Module):
    """Analysis by synthesis: a learned background, a block sprite turned by atan2(v, u) and moved to
    (x, y), an agent sprite moved to its (x, y); the six numbers are one Linear read-out of the latent, so
    the pose has to be linear in it. Sprites are learned RGB + alpha images (block 32 px, agent 16 px)."""

    def __init__(self, dim: int, size: int = 64, block_px: int = 32, agent_px: int = 16):
        super().__init__()
        self.size, self.block_scale, self.agent_scale = size, size / block_px, size / agent_px
        self.pose = nn.Linear(dim, 6)
        self.block_alpha = nn.Parameter(_disc_logits(block_px, 0.5, half=True))
        self.block_rgb = nn.Parameter(torch.zeros(3, block_px, block_px))
        self.agent_alpha = nn.Parameter(_disc_logits(agent_px, 0.4))
        self.agent_rgb = nn.Parameter(torch.zeros(3, agent_px, agent_px))
        self.background = nn.Parameter(torch.zeros(3, size, size))

    def _place(self, rgb: torch.Tensor, alpha: torch.Tensor, a: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(N, 4, S, S) rgb + alpha of a sprite warped by the canvas -> sprite map x_s = a (p - t)."""
        theta = torch.cat([a, -(a @ t[..., None])], -1)
        grid = F.affine_grid(theta, (len(a), 4, self.size, self.size), align_corners=False)
        rgba = torch.cat([torch.tanh(rgb), torch.sigmoid(alpha)])
        return F.grid_sample(rgba.expand(len(a), -1, -1, -1), grid, align_corners=False)

    def forward(self, z: torch.Tensor, rotate: bool = True, flat: bool = False) -> torch.Tensor:
        """``rotate`` False: sprites keep angle 0; ``flat``: each sprite is drawn in its mean colour (so
        only its alpha decides its shape)."""
        p = self.pose(z)
        cs = F.normalize(p[:, 2:4], dim=-1, eps=1e-6) if rotate else p.new_tensor([[1.0, 0.0]]).expand(len(z), 2)
        rot_t = torch.stack([cs, torch.stack([-cs[:, 1], cs[:, 0]], -1)], 1)   # R(angle) transposed
        eye = torch.eye(2).expand(len(z), 2, 2)
        brgb, argb = self.block_rgb, self.agent_rgb
        if flat:
            brgb, argb = (c.mean((1, 2), keepdim=True).expand_as(c) for c in (brgb, argb))
        blk = self._place(brgb, self.block_alpha, self.block_scale * rot_t, torch.tanh(p[:, :2]))
        agt = self._place(argb, self.agent_alpha, self.agent_scale * eye, torch.tanh(p[:, 4:6]))
        img = torch.tanh(self.background).expand(len(z), -1, -1, -1)
        img = img * (1 - blk[:, 3:]) + blk[:, :3] * blk[:, 3:]
        return img * (1 - agt[:, 3:]) + agt[:, :3] * agt[:, 3:]


def crop_moments(crop: torch.Tensor) -> torch.Tensor:
    """Shape statistics of a crop (N, 3, S, S) in [-1, 1]: per channel, the darkness centroid and its
    central moments of order 2 and 3 under a Gaussian window (N, 27); no colour is singled out."""
    ax = torch.linspace(-1, 1, crop.shape[-1])
    win = torch.exp(-(ax[None] ** 2 + ax[:, None] ** 2) / (2 * 0.5 ** 2))
    d = (1 - crop) / 2 * win
    m = d.sum((2, 3)) + 1e-6
    cx, cy = (d * ax).sum((2, 3)) / m, (d * ax[:, None]).sum((2, 3)) / m
    dx, dy = ax[None, None, None, :] - cx[..., None, None], ax[None, None, :, None] - cy[..., None, None]
    mom = [(d * dx ** p * dy ** q).sum((2, 3)) / m for p in range(4) for q in range(4 - p) if p + q >= 2]
    return torch.cat([cx, cy] + mom, 1)


def sprite_loss(pred: torch.Tensor, target: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted MSE over a pyramid (1x ... 32x average pooling: misplaced sprites still overlap at coarse
    levels) + each channel's darkness mass and centroid (a pull from anywhere in the frame)."""
    loss = pred.new_zeros(())
    for k in (1, 2, 4, 8, 16, 32):
        pk, tk, wk = (F.avg_pool2d(x, k) if k > 1 else x for x in (pred, target, w))
        loss = loss + weighted_mse(pk, tk, wk)
    ax = torch.linspace(-1, 1, pred.shape[-1])

    def moments(img: torch.Tensor) -> torch.Tensor:
        d = (1 - img) / 2
        return torch.stack([(d * ax).mean((2, 3)), (d * ax[:, None]).mean((2, 3)), d.mean((2, 3))], -1)
    return loss + 10 * F.mse_loss(moments(pred), moments(target))


class MomentBasis(nn.Module):
    """Orthogonal (Legendre) polynomials L_p(u) L_q(v), p + q <= order, over the image square."""

    def __init__(self, size: int, order: int):
        super().__init__()
        u = torch.linspace(-1, 1, size, dtype=torch.float64)
        leg = [torch.ones_like(u), u]
        for n in range(1, order):
            leg.append(((2 * n + 1) * u * leg[n] - n * leg[n - 1]) / (n + 1))
        basis = [leg[q][:, None] * leg[p][None, :] for p in range(order + 1) for q in range(order + 1 - p)]
        self.register_buffer("basis", torch.stack(basis).float() / (size * size), persistent=False)

    def forward(self, u8: torch.Tensor) -> torch.Tensor:
        """uint8 frames (N, H, W, 3) -> (N, K * 3): each channel's darkness projected on the basis."""
        dark = 1 - u8.float() / 255
        return torch.einsum("nhwc,khw->nkc", dark, self.basis).flatten(1)


def target_of(u8: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 frames (N, H, W, 3) -> ([-1, 1] target (N, 3, size, size), foreground weights (N, 1, size, size))."""
    x, w = reconstruction_target(u8)
    if size != x.shape[-1]:  # the weights are affine in the foreground mask, so pooling them pools the mask
        k = x.shape[-1] // size
        x, w = F.avg_pool2d(x, k), F.avg_pool2d(w, k)
    return x, w


def main() -> None:
    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI sets it
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--decoder", choices=("deconv", "broadcast", "moments", "spatial", "difference", "sprite"),
                   default="broadcast")
    p.add_argument("--order", type=int, default=4, help="moments: highest polynomial order")
    p.add_argument("--sprite-warmup", type=int, default=600, help="sprite: steps before the sprites turn")
    p.add_argument("--sprite-fixed", type=int, default=0,
                   help="sprite: steps before the sprites' shapes are learned (until then: fixed one-colour shapes)")
    p.add_argument("--crop", choices=("sprite", "pixels"), default=None,
                   help="sprite: also draw from the latent the 32 px crop of the frame centred where the block "
                        "sprite sits (or, as a diagnostic, on the block-coloured pixels' centroid)")
    p.add_argument("--crop-after", type=int, default=0, help="crop: steps before its loss starts (tracker first)")
    p.add_argument("--crop-target", choices=("pixels", "moments"), default="pixels",
                   help="crop: draw its pixels, or predict its windowed central moments (crop_moments)")
    p.add_argument("--size", type=int, default=32, help="reconstruction target size (64 or 32)")
    p.add_argument("--minutes", type=float, default=12.0)
    p.add_argument("--probe-every", type=int, default=500)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--train-frames", type=int, default=20000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init", default=None, help="start the encoder from this world-model checkpoint's encoder")
    args = p.parse_args()
    ds = load_dataset(args.data, mmap=True)
    rng = np.random.default_rng(args.seed)
    f_tr, y_tr = sample(ds["train"], args.train_frames, rng)
    f_te, y_te = sample(ds["test"], 1000, rng)
    cfg = ModelConfig(image_size=f_tr.shape[1])
    torch.manual_seed(args.seed)
    enc = Encoder(cfg)
    crop_dec: nn.Module | None = None
    if args.init:
        enc.load_state_dict(load_checkpoint(args.init)[0].encoder.state_dict())
    if args.decoder == "deconv":
        if args.size != cfg.image_size:
            raise ValueError("the deconv decoder draws full-size frames: use --size 64")
        dec: nn.Module = Decoder(cfg)
        init_decoder_bias(dec, f_tr[:2000].numpy())
    elif args.decoder == "sprite":
        dec = SpriteDecoder(cfg.visual_dim, cfg.image_size)
        if args.crop == "pixels":
            c = torch.cat([block_moments(f_tr[i:i + 2000])[:, :2] for i in range(0, len(f_tr), 2000)]).numpy()
            block_centroids = c * 2 - 1                                     # image widths -> [-1, 1]
        if args.crop and args.crop_target == "pixels":
            crop_dec = Decoder(replace(cfg, image_size=32))
            init_decoder_bias(crop_dec, f_tr[:2000].numpy())
        elif args.crop:
            crop_dec = nn.Sequential(nn.Linear(cfg.visual_dim, 256), nn.GELU(), nn.Linear(256, 27))
        with torch.no_grad():
            dec.background.copy_(torch.atanh(to_input(f_tr[:2000]).mean(0).clamp(-0.95, 0.95)))
    elif args.decoder == "difference":
        dec = Decoder(replace(cfg, visual_dim=2 * cfg.visual_dim))
        i, t = rng.integers(0, len(ds["train"]), len(f_tr)), rng.integers(0, ds["train"].states.shape[1] - 1, len(f_tr))
        f_next = torch.from_numpy(np.ascontiguousarray(ds["train"].frames[i, t + 1]))
        f_now = torch.from_numpy(np.ascontiguousarray(ds["train"].frames[i, t]))
    elif args.decoder == "spatial":
        dec = SpatialDecoder(cfg.channels[-1])
        init_decoder_bias(dec, f_tr[:2000].numpy())
    elif args.decoder == "broadcast":
        dec = BroadcastDecoder(cfg.visual_dim, args.size)
        init_decoder_bias(dec, f_tr[:2000].numpy())
    else:
        moments = MomentBasis(cfg.image_size, args.order)
        m_all = torch.cat([moments(f_tr[i:i + 1000]) for i in range(0, len(f_tr), 1000)])
        m_mu, m_sd = m_all.mean(0), m_all.std(0) + 1e-6
        m_all = (m_all - m_mu) / m_sd
        dec = nn.Sequential(nn.Linear(cfg.visual_dim, 256), nn.GELU(), nn.Linear(256, m_all.shape[1]))
    modules = [enc, dec] + ([] if crop_dec is None else [crop_dec])
    opt = torch.optim.Adam([q for m in modules for q in m.parameters()], lr=args.lr)
    g = torch.Generator().manual_seed(args.seed)
    variant = f"moments{args.order}" if args.decoder == "moments" else f"{args.decoder}{args.size}"
    name = f"angle_autoencoder_{variant}"
    name += "_init" if args.init else ""
    name += f"_fixed{args.sprite_fixed}" if args.sprite_fixed else ""
    if args.crop:
        name += f"_crop{args.crop}" + ("_moments" if args.crop_target == "moments" else "")
        name += f"_after{args.crop_after}" if args.crop_after else ""
    curve, step, t0 = [], 0, time.perf_counter()
    bar = tqdm(desc=f"{args.decoder}{args.size}", unit="step")
    while time.perf_counter() - t0 < 60 * args.minutes:
        idx = torch.randint(0, len(f_tr), (64,), generator=g)
        if args.decoder == "sprite":  # the sprites move (fixed shapes), then also turn, then learn their shapes
            moving_only, fixed_shape = step < args.sprite_warmup, step < max(args.sprite_warmup, args.sprite_fixed)
            dec.block_alpha.requires_grad_(not fixed_shape)
            dec.agent_alpha.requires_grad_(not fixed_shape)
            target, w = target_of(f_tr[idx], 64)
            z = enc(to_input(f_tr[idx]))
            loss = sprite_loss(dec(z, rotate=not moving_only, flat=step < args.sprite_fixed), target, w)
            if crop_dec is not None and step >= args.crop_after:  # the frame around where the block sprite sits
                at = torch.tanh(dec.pose(z)[:, :2]).detach()
                if args.crop == "pixels":  # diagnostic: centred on the block-coloured pixels instead
                    at = torch.from_numpy(block_centroids[idx.numpy()]).float()
                theta = torch.cat([torch.eye(2).expand(len(z), 2, 2) * 0.5, at[:, :, None]], -1)
                grid = F.affine_grid(theta, (len(z), 3, 32, 32), align_corners=False)
                crop = F.grid_sample(target, grid, align_corners=False, padding_mode="border")
                cw = F.grid_sample(w, grid, align_corners=False, padding_mode="border")
                if args.crop_target == "moments":
                    m = crop_moments(crop)
                    m = (m - m.mean(0)) / (m.std(0) + 1e-6)
                    loss = loss + F.mse_loss(crop_dec(z), m)
                else:
                    loss = loss + weighted_mse(crop_dec(z), crop, cw)
        elif args.decoder == "difference":
            a, b = to_input(f_now[idx]), to_input(f_next[idx])
            z = enc(torch.cat([a, b]))
            target = (b - a) / 2
            w = 1 + (FOREGROUND_WEIGHT - 1) * (target.abs().amax(1, keepdim=True) > 0.02).float()
            loss = weighted_mse(dec(torch.cat([z[:64], z[64:]], -1)), target, w)
        elif args.decoder == "spatial":
            side = cfg.image_size // 8
            target, w = target_of(f_tr[idx], 64)
            fmap = enc.trunk(to_input(f_tr[idx])).view(64, -1, side, side)
            loss = weighted_mse(dec(fmap), target, w)
        elif args.decoder == "moments":
            loss = F.mse_loss(dec(enc(to_input(f_tr[idx]))), m_all[idx])
        else:
            target, w = target_of(f_tr[idx], args.size)
            loss = weighted_mse(dec(enc(to_input(f_tr[idx]))), target, w)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.4f}", refresh=False)
        if step % args.probe_every == 0:
            enc.eval()
            r2 = scores(ridge_r2(features(enc, f_tr[:4000]), y_tr[:4000], features(enc, f_te), y_te))
            rec = {"step": step, "minutes": round((time.perf_counter() - t0) / 60, 2), "loss": round(loss.item(), 5),
                   **r2}
            if args.decoder == "spatial":
                c = cfg.channels[-1]
                pooled = lambda x: enc.trunk(x).view(len(x), c, -1).mean(-1)  # noqa: E731
                rec["trunk"] = scores(ridge_r2(features(enc.trunk, f_tr[:4000]), y_tr[:4000],
                                               features(enc.trunk, f_te), y_te, lam=0.1))
                rec["trunk_avg"] = scores(ridge_r2(features(pooled, f_tr[:4000]), y_tr[:4000],
                                                   features(pooled, f_te), y_te))
            enc.train()
            curve.append(rec)
            bar.write(str(curve[-1]))
            report(name, {**vars(args), "curve": curve}, RESULTS)  # after every probe: an interrupted run keeps its curve
    bar.close()


if __name__ == "__main__":
    main()
