"""Training-step throughput of the world model on synthetic windows (CPU).

One step = encode a batch of 4-frame windows (B, 4, 64, 64, 3) uint8 + proprio, sequence_loss +
0.1 x curvature + variance hinge, backward, Adam step. Reports the median windows/s over timed chunks
after warm-up, parameter counts and the config, as JSON on stdout and in
benchmarks/results/train_speed.json.

    .venv/bin/python benchmarks/train_speed.py                      # default config
    .venv/bin/python benchmarks/train_speed.py --candidates         # also the candidate trunks
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from adajepa_mini.model import (  # noqa: E402
    Decoder, ModelConfig, WorldModel, count_parameters, parameter_groups,
)
from adajepa_mini.objectives import curvature, variance_hinge  # noqa: E402
from adajepa_mini.settings import set_threads  # noqa: E402

# Candidate encoder trunks for 64 px input; the default ModelConfig is "s8_c48".
CANDIDATES: dict[str, dict] = {
    # 8x8x48 before the head (3072 features), patchify rb1 (stride 4)
    "s8_c48": dict(channels=(32, 48, 48, 48, 48), strides=(4, 2, 1, 1, 1)),
    # 8x8x64 (4096 features)
    "s8_c64": dict(channels=(32, 64, 64, 64, 64), strides=(4, 2, 1, 1, 1)),
    # 4x4x128 (2048 features), patchify rb1
    "s16_c128": dict(channels=(32, 64, 128, 128, 128), strides=(4, 2, 2, 1, 1)),
    # the prototype's trunk: 3x3 stride-2 rb1 at 32x32, 4x4x128
    "s16_c128_stride2_rb1": dict(channels=(32, 32, 64, 128, 128), strides=(2, 2, 2, 2, 1)),
    # the default trunk with GroupNorm instead of BatchNorm
    "s8_c48_groupnorm": dict(channels=(32, 48, 48, 48, 48), strides=(4, 2, 1, 1, 1), norm="group"),
}


def measure(cfg: ModelConfig, batch: int, seconds: float, chunk_steps: int = 3, warmup: int = 2) -> dict:
    """Median windows/s of full training steps with config cfg."""
    torch.manual_seed(0)
    model = WorldModel(cfg).train()
    groups = parameter_groups(model)
    opt = torch.optim.Adam([
        {"params": groups["encoder"], "lr": 1e-4},
        {"params": groups["predictor"], "lr": 5e-4},
        {"params": groups["action_proprio"], "lr": 5e-4},
    ])
    L = cfg.history + 1
    g = torch.Generator().manual_seed(0)
    pixels = torch.randint(0, 256, (batch, L, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8, generator=g)
    proprio = torch.randn(batch, L, cfg.proprio_dim_in, generator=g)
    actions = torch.randn(batch, L - 1, cfg.action_dim_in, generator=g)

    def step() -> float:
        z = model.encode(pixels, proprio)
        loss = model.sequence_loss(z, actions) + 0.1 * curvature(z[..., : cfg.visual_dim])
        loss = loss + variance_hinge(z[..., : cfg.visual_dim])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss.detach())

    for _ in range(warmup):
        step()
    rates: list[float] = []
    cpu_rates: list[float] = []  # windows per process-CPU-second (about wall rate / threads when idle)
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end or len(rates) < 3:
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(chunk_steps):
            step()
        rates.append(chunk_steps * batch / (time.perf_counter() - t0))
        cpu_rates.append(chunk_steps * batch / (time.process_time() - c0))
    return {
        "windows_per_s": round(statistics.median(rates), 1),
        "windows_per_s_min": round(min(rates), 1),
        "windows_per_s_max": round(max(rates), 1),
        "windows_per_cpu_s": round(statistics.median(cpu_rates), 1),
        "chunks": len(rates),
        "step_ms": round(1000 * batch / statistics.median(rates), 1),
        "params": {
            "encoder": count_parameters(model.encoder),
            "encoder_trunk": count_parameters(model.encoder) - count_parameters(model.encoder.proj),
            "encoder_proj": count_parameters(model.encoder.proj),
            "predictor": count_parameters(model.predictor),
            "proprio_encoder": count_parameters(model.proprio_encoder),
            "action_encoder": count_parameters(model.action_encoder),
            "decoder": count_parameters(Decoder(cfg)),
        },
        "config": cfg.to_dict(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="torch threads (2 collapses if the machine is busy)")
    ap.add_argument("--batch", type=int, default=64, help="windows per training step")
    ap.add_argument("--seconds", type=float, default=20.0, help="timed seconds per config (after warm-up)")
    ap.add_argument("--candidates", action="store_true", help="also measure the candidate trunks")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "train_speed.json"))
    args = ap.parse_args()
    threads = set_threads(args.threads)

    result = {
        "benchmark": "train_speed",
        "threads": threads,
        "batch": args.batch,
        "torch": torch.__version__,
        "machine": f"{platform.machine()} {os.cpu_count()} cpus",
        "loadavg_1min_before": round(os.getloadavg()[0], 2),
        "default": measure(ModelConfig(), args.batch, args.seconds),
    }
    if args.candidates:
        result["candidates"] = {
            name: measure(ModelConfig(**kw), args.batch, args.seconds) for name, kw in CANDIDATES.items()
        }
    # other processes on a 2-core machine can cut 2-thread throughput several-fold: check this
    result["loadavg_1min_after"] = round(os.getloadavg()[0], 2)
    result["target_windows_per_s"] = 200
    result["meets_target"] = result["default"]["windows_per_s"] >= 200
    text = json.dumps(result, indent=2)
    print(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(text + "\n")
    os.replace(tmp, out)


if __name__ == "__main__":
    main()
