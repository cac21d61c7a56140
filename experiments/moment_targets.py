"""How good a target are the block-silhouette moments (``objectives.block_moments``)? No learning, pixels only.

Usage: python experiments/moment_targets.py --data data/pushobj [--frames 2000]
Per block shape of the dataset, on random frames of the train / test splits:
- ``pose_r2_order3`` / ``pose_r2_order4``: ridge R^2 from the moments (to order 3 or 4) to block x, y and
  cos / sin of k x angle (k = the shape's rotational symmetry): how much of the pose the target holds.
- ``clipped_fraction``: share of frames whose block shows under 90% of the shape's median pixel count
  (cut by the frame edge or covered by the pusher).
- ``second_moments_r2_full_mass``: R^2 of mu20, mu11, mu02 from the exact trigonometric function of the angle
  (1, cos 2a, sin 2a) on the other frames: what is left is rasterisation jitter of a small block.
Writes experiments/results/moment_targets_<dataset name>.json.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # for common.report

from adajepa_mini.data import Split, load_dataset  # noqa: E402
from adajepa_mini.envs.pushobj import BLOCK_COLOUR  # noqa: E402
from adajepa_mini.envs.shapes import get_shape  # noqa: E402
from adajepa_mini.objectives import block_moments  # noqa: E402
from adajepa_mini.probe import SHAPE_PROBE_TARGETS, pose_targets, ridge_r2  # noqa: E402
from adajepa_mini.settings import set_threads  # noqa: E402
from common import report  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def frames_of(split: Split, shape: str, n: int, rng: np.random.Generator) -> tuple[torch.Tensor, np.ndarray]:
    """``n`` random frames (uint8) and states of one shape's trajectories."""
    pool = np.flatnonzero(np.asarray(split.shapes) == shape)
    traj, t = rng.choice(pool, n), rng.integers(0, split.states.shape[1], n)
    frames = np.stack([split.frames[a, b] for a, b in zip(traj, t)])
    return torch.from_numpy(frames), np.asarray(split.states[traj, t])


def main() -> None:
    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI sets it
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="dataset directory with frames")
    p.add_argument("--frames", type=int, default=2000, help="training frames per shape (a quarter for test)")
    args = p.parse_args()
    ds = load_dataset(args.data, mmap=True)
    rng = np.random.default_rng(0)
    out: dict = {"data": args.data, "frames": args.frames, "shapes": {}}
    for name in dict.fromkeys(ds["test"].shapes):
        k = get_shape(name).symmetry
        (f_tr, s_tr), (f_te, s_te) = (frames_of(ds[split], name, n, rng)
                                      for split, n in (("train", args.frames), ("test", args.frames // 4)))
        row: dict = {"symmetry": k}
        for order in (3, 4):
            a, b = (block_moments(f, order).double().numpy() for f in (f_tr, f_te))
            r2 = ridge_r2(a, pose_targets(s_tr, k), b, pose_targets(s_te, k), lam=1e-4)
            row[f"pose_r2_order{order}"] = {t: round(float(v), 4) for t, v in zip(SHAPE_PROBE_TARGETS, r2)}
        second = block_moments(f_tr, 2)  # centroid + mu20, mu11, mu02
        mass = ((f_tr.int() - torch.tensor(BLOCK_COLOUR)).abs() < 20).all(-1).sum((1, 2)).numpy()
        full = mass >= 0.9 * np.median(mass)
        row["clipped_fraction"] = round(float(1 - full.mean()), 4)
        angle = s_tr[full, 4]
        x = np.stack([np.ones_like(angle), np.cos(2 * angle), np.sin(2 * angle)], 1)
        y = second[torch.from_numpy(full)][:, 2:].double().numpy()
        resid = y - x @ np.linalg.lstsq(x, y, rcond=None)[0]
        row["second_moments_r2_full_mass"] = [round(float(v), 4) for v in 1 - resid.var(0) / y.var(0)]
        out["shapes"][name] = row
    report(f"moment_targets_{Path(args.data).name}", out, RESULTS)


if __name__ == "__main__":
    main()
