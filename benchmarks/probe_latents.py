"""What a checkpoint's latents carry: ridge (linear) and MLP probe R^2 for the block pose and agent position.

Usage: python benchmarks/probe_latents.py --checkpoint CKPT --data DATASET_DIR
The linear probe is the training metric (targets: block x, y >= 0.9, cos/sin of the angle >= 0.8); the
MLP probe on the visual latent says whether a quantity is there at all when the linear read-out misses it.
``r2_by_shape``: per block shape, ridge R^2 of x, y and cos / sin of (symmetry order x angle) from the visual
latent (the angle of a Z is defined modulo pi, of a + modulo pi / 2; see ``probe.shape_probe``).
"""
from __future__ import annotations

import argparse

from adajepa_mini.checkpoint import load_checkpoint
from adajepa_mini.data import load_dataset
from adajepa_mini.probe import linear_probe, shape_probe
from adajepa_mini.settings import set_threads
from common import report


def main() -> None:
    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI sets it
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="dataset directory (frames needed)")
    p.add_argument("--name", default=None, help="result name (default: probe_<checkpoint stem>)")
    args = p.parse_args()
    model, _ = load_checkpoint(args.checkpoint)
    ds = load_dataset(args.data, mmap=True)
    r2 = linear_probe(model, ds["train"], ds["test"], mlp=True)
    name = args.name or f"probe_{args.checkpoint.replace('/', '_').removesuffix('.pt')}"
    by_shape = shape_probe(model, ds["train"], ds["test"])
    report(name, {"checkpoint": args.checkpoint, "data": args.data, "r2": r2, "r2_by_shape": by_shape})


if __name__ == "__main__":
    main()
