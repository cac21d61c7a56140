"""Can the encoder carry the block angle at all? Upper and lower bounds for issue 3's angle probe.

Usage: python experiments/angle_capacity.py --data data/pusht [--checkpoint CKPT] [--supervised-steps 1000]
                                           [--autoencoder-steps 0]
- ``supervised``: the model's ``Encoder`` (same config) + a linear head trained *with the true state* on
  block x, y, cos, sin and agent x, y: an upper bound (not a training method: the world model never sees
  states); R^2 on held-out frames.
- ``checkpoint_trunk`` / ``checkpoint_latent``: ridge probes of a trained model's trunk features (before
  ``encoder.proj``) and of its visual latent (ridge lambda 0.1 for both): where the angle is lost.
- ``pixels_centroid`` / ``pixels_moments``: no learning at all: the centroid of the block-coloured pixels of
  each frame, then that plus their 2nd- and 3rd-order central moments, as ridge features. What a latent
  that knows only where the block's pixels are can reach (x/y below 1: the body origin is not the
  silhouette's centroid), and how linear the angle is in the silhouette's shape moments.
- ``autoencoder`` (with --autoencoder-steps N): encoder + the shipped ``Decoder`` trained on the
  foreground-weighted reconstruction loss alone; ridge probe of its latent: does pixel reconstruction
  alone teach the angle at this size?
Writes experiments/results/angle_capacity.json.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # for common.report

from adajepa_mini.checkpoint import load_checkpoint  # noqa: E402
from adajepa_mini.data import load_dataset  # noqa: E402
from adajepa_mini.decoder import init_decoder_bias  # noqa: E402
from adajepa_mini.model import Decoder, Encoder, ModelConfig  # noqa: E402
from adajepa_mini.objectives import block_moments, reconstruction_loss  # noqa: E402
from adajepa_mini.probe import PROBE_TARGETS, probe_targets, ridge_r2  # noqa: E402
from adajepa_mini.settings import set_threads  # noqa: E402
from common import report  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def sample(split, n: int, rng: np.random.Generator) -> tuple[torch.Tensor, np.ndarray]:
    """n random frames (uint8, N x H x W x 3) and their 6 probe targets."""
    i, t = rng.integers(0, len(split), n), rng.integers(0, split.states.shape[1], n)
    return torch.from_numpy(np.ascontiguousarray(split.frames[i, t])), probe_targets(np.asarray(split.states[i, t]))


def to_input(u8: torch.Tensor) -> torch.Tensor:
    return u8.permute(0, 3, 1, 2).float() / 127.5 - 1


@torch.no_grad()
def features(fn, frames: torch.Tensor, chunk: int = 500) -> np.ndarray:
    return torch.cat([fn(to_input(frames[i:i + chunk])) for i in range(0, len(frames), chunk)]).double().numpy()


def scores(r2: np.ndarray) -> dict[str, float]:
    return {k: round(float(v), 3) for k, v in zip(PROBE_TARGETS, r2)}


def train_encoder(cfg: ModelConfig, frames: torch.Tensor, loss_fn, head: torch.nn.Module, steps: int,
                  desc: str, seed: int = 0) -> Encoder:
    """Adam(1e-3), batch 64, on ``loss_fn(encoder, head, batch_indices)``; returns the encoder in eval mode."""
    torch.manual_seed(seed)
    enc = Encoder(cfg)
    opt = torch.optim.AdamW(list(enc.parameters()) + list(head.parameters()), lr=1e-3)
    g = torch.Generator().manual_seed(seed)
    for _ in (bar := tqdm(range(steps), desc=desc)):
        idx = torch.randint(0, len(frames), (64,), generator=g)
        loss = loss_fn(enc, head, idx)
        opt.zero_grad()
        loss.backward()
        opt.step()
        bar.set_postfix(loss=f"{loss.item():.4f}", refresh=False)
    return enc.eval()


def main() -> None:
    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI sets it
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="dataset directory with frames (e.g. data/pusht)")
    p.add_argument("--checkpoint", default=None, help="also probe this model's trunk features and latent")
    p.add_argument("--supervised-steps", type=int, default=1000)
    p.add_argument("--autoencoder-steps", type=int, default=0)
    p.add_argument("--train-frames", type=int, default=8000)
    args = p.parse_args()
    ds = load_dataset(args.data, mmap=True)
    rng = np.random.default_rng(0)
    f_tr, y_tr = sample(ds["train"], args.train_frames, rng)
    f_te, y_te = sample(ds["test"], 1000, rng)
    model = load_checkpoint(args.checkpoint)[0] if args.checkpoint else None
    cfg = model.cfg if model is not None else ModelConfig(image_size=f_tr.shape[1])
    out: dict = {"data": args.data, "checkpoint": args.checkpoint, "train_frames": len(f_tr), "test_frames": 1000}
    n_fit = min(4000, len(f_tr))
    if model is not None:
        for name, fn in (("checkpoint_trunk", model.encoder.trunk), ("checkpoint_latent", model.encoder)):
            a, b = features(fn, f_tr[:n_fit]), features(fn, f_te)
            out[name] = scores(ridge_r2(a, y_tr[:n_fit], b, y_te, lam=1e-1))
    m_tr, m_te = (block_moments(f).double().numpy() for f in (f_tr, f_te))   # centroid, then central moments
    out["pixels_centroid"] = scores(ridge_r2(m_tr[:, :2], y_tr, m_te[:, :2], y_te, lam=1e-4))
    out["pixels_moments"] = scores(ridge_r2(m_tr, y_tr, m_te, y_te, lam=1e-4))
    if args.supervised_steps > 0:
        mu, sd = y_tr.mean(0), y_tr.std(0) + 1e-6
        y = torch.tensor((y_tr - mu) / sd, dtype=torch.float32)
        head = torch.nn.Linear(cfg.visual_dim, y.shape[1])
        enc = train_encoder(cfg, f_tr, lambda e, h, i: ((h(e(to_input(f_tr[i]))) - y[i]) ** 2).mean(), head,
                            args.supervised_steps, "supervised")
        with torch.no_grad():
            pred = head(torch.from_numpy(features(enc, f_te)).float()).numpy() * sd + mu
        out["supervised"] = scores(1 - ((pred - y_te) ** 2).sum(0) / ((y_te - y_te.mean(0)) ** 2).sum(0))
        out["supervised_steps"] = args.supervised_steps
    if args.autoencoder_steps > 0:
        dec = Decoder(cfg)
        init_decoder_bias(dec, f_tr.numpy())
        enc = train_encoder(cfg, f_tr, lambda e, d, i: reconstruction_loss(d(e(to_input(f_tr[i]))), f_tr[i]), dec,
                            args.autoencoder_steps, "autoencoder")
        a, b = features(enc, f_tr[:n_fit]), features(enc, f_te)
        out["autoencoder"] = scores(ridge_r2(a, y_tr[:n_fit], b, y_te))
        out["autoencoder_steps"] = args.autoencoder_steps
    report("angle_capacity", out, RESULTS)


if __name__ == "__main__":
    main()
