"""Command line: ``python -m adajepa_mini <command> --help``."""
from __future__ import annotations

import argparse
import json
import sys

from . import settings


def _csv(text: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in text.split(",") if s.strip())


def cmd_collect(args: argparse.Namespace) -> None:
    from .data import CollectConfig, PolicyConfig, collect, load_dataset

    policy = PolicyConfig(push_prob=args.push_prob)
    cfg = CollectConfig(out=args.out, env=args.env, shapes=_csv(args.shapes), trajectories=args.trajectories,
                        steps=args.steps, seed=args.seed, image_size=args.image_size,
                        test_fraction=args.test_fraction, overwrite=args.overwrite, policy=policy)
    path = collect(cfg, progress=not args.quiet)
    meta = load_dataset(path, mmap=True).meta
    print(json.dumps({"dataset": str(path), **meta["summary"]}, indent=2))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m adajepa_mini", description=__doc__)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default $ADAJEPA_THREADS or 1)")
    sub = p.add_subparsers(dest="command", required=True, metavar="command")

    c = sub.add_parser("collect", help="collect a reward-free offline dataset",
                       description="Collect exploration trajectories and write a dataset directory atomically.")
    c.add_argument("--env", default="pushobj", help="environment family (pushobj)")
    c.add_argument("--shapes", default="T", help="comma-separated block shapes, e.g. T,L,Z,+")
    c.add_argument("--trajectories", type=int, default=200, help="number of trajectories")
    c.add_argument("--steps", type=int, default=100, help="env steps per trajectory")
    c.add_argument("--seed", type=int, default=0, help="master seed")
    c.add_argument("--image-size", type=int, default=64, help="frame size in pixels")
    c.add_argument("--test-fraction", type=float, default=0.1, help="held-out fraction of trajectories")
    c.add_argument("--push-prob", type=float, default=0.7, help="probability a policy segment pushes the block")
    c.add_argument("--out", required=True, help="output dataset directory")
    c.add_argument("--overwrite", action="store_true", help="replace an existing dataset (atomically)")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_collect)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    settings.set_threads(args.threads)
    try:
        args.func(args)
    except (ValueError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
