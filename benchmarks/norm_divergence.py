"""How far a buffer's BatchNorm statistics are from the shipped model's, per visual shift (for ``--norm-gate``).

Usage: python benchmarks/norm_divergence.py [--checkpoint CKPT] [--episodes 6] [--chunks 5]
For each shift, ``--episodes`` random-action PushT episodes (env seeds 100, 101, ...: tuning seeds) of
``--chunks`` executed chunks give a recent buffer of chunks + 1 frames; its divergence is
``EpisodeStatistics.divergence`` (the statistics gate's measure). Writes benchmarks/results/norm_divergence.json.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from adajepa_mini.adaptation import EpisodeStatistics, stream_statistics
from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.data import FRAMESKIP
from adajepa_mini.envs import SHIFTS, PushObjEnv
from adajepa_mini.settings import set_threads
from adajepa_mini.shipped import ShippedBundle
from common import report


def buffer_frames(shift: str | None, seed: int, chunks: int) -> np.ndarray:
    """The first frame and the frame after each of ``chunks`` random-action chunks."""
    env, rng = PushObjEnv("T", shift=shift), np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    frames = [obs["pixels"]]
    for _ in range(chunks):
        for a in rng.uniform(-1, 1, (FRAMESKIP, 2)).astype(np.float32):
            obs, *_ = env.step(a)
        frames.append(obs["pixels"])
    return np.stack(frames)


def main() -> None:
    set_threads()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=str(ShippedBundle("pusht").checkpoint))
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--chunks", type=int, default=5)
    args = p.parse_args()
    model, _ = load_checkpoint(args.checkpoint)
    model.eval()
    stats = EpisodeStatistics(model.encoder, 1)
    out = {}
    for shift in (None, *SHIFTS):
        div = []
        for seed in range(100, 100 + args.episodes):
            x = torch.from_numpy(buffer_frames(shift, seed, args.chunks))
            with torch.no_grad(), stream_statistics(model.encoder, None, groups=1) as record:
                model.trunk_features(x)
            div.append(float(stats.divergence(record)[0]))
        out[shift or "clean"] = {"min": round(min(div), 3), "median": round(float(np.median(div)), 3),
                                 "max": round(max(div), 3)}
    report("norm_divergence", {"checkpoint": args.checkpoint, "episodes": args.episodes, "chunks": args.chunks,
                               "divergence": out})


if __name__ == "__main__":
    main()
