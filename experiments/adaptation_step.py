"""Why does the paper's adaptation step overshoot? The geometry of one step, and two optimiser changes not in the library.

Usage: python experiments/adaptation_step.py [--checkpoint adajepa_mini/checkpoints/pusht.pt] [--seed 100]
Replays held-out trajectories (as ``adajepa_mini.diagnostic`` does), clean and dark:

- ``geometry``: with 5 chunks in each episode's recent5 buffer, per tensor of the paper's trainable set
  (predlast+enclast): the buffer loss, the gradient norm |g|, the length of a fresh Adam's first step
  (lr * g / (|g| + eps): about lr per weight, lr * sqrt(n) in all), cos(sign g, g) (how much of that step points
  along the gradient) and |W|, means over the episodes. The same step length on clean and dark buffers, whose
  gradients differ ~10x, is the point.
- ``optimisers``: next-chunk errors (mean over k = 1..K, ratio to frozen, frozen space) of the paper's
  predlast+enclast, predlast+encfrozen and predhead+encfrozen (the predictor's output layer) with a fresh Adam
  every MPC step (as the library), a persistent Adam (moments kept across an episode's MPC steps), a loss of
  one-step + open-loop rollout error over the buffer, SGD, and a Polyak step (w -= c (L - L*) / |g|^2 g, no
  step once the buffer loss L is at the target L*). Updates use the library's ``optimizer_step`` on the
  adapter's own weights (Polyak: here), the buffers are filled by ``Adapter.observe`` with U = 0.

Writes experiments/results/adaptation_step_<checkpoint stem>_seed<seed>.json.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.func import grad, grad_and_value

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # for common.report

from adajepa_mini.adaptation import ADAM_EPS, AdaptConfig, Adapter, optimizer_step  # noqa: E402
from adajepa_mini.adaptation.update import Scratch  # noqa: E402
from adajepa_mini.checkpoint import load_checkpoint  # noqa: E402
from adajepa_mini.data import load_goal_split  # noqa: E402
from adajepa_mini.diagnostic import (error_curves, frozen_references, make_replay, next_chunk_errors,  # noqa: E402
                                     summarise)
from adajepa_mini.settings import set_threads  # noqa: E402
from adajepa_mini.shipped import default_goal_source  # noqa: E402
from common import report  # noqa: E402

CHUNKS, HORIZON, EPISODES = 10, 5, 20
PAPER, HEAD = "predlast+enclast", "predhead+encfrozen"
ROLLOUT, PERSIST = {"rollout_weight": 1.0}, {"persistent": True}
VARIANTS = {  # name: (preset, optimizer, pred_lr, enc_lr, options); polyak: (fraction, target loss)
    "paper: adam fresh": (PAPER, "adam", 5e-4, 1e-4, {}),
    "paper: adam persistent": (PAPER, "adam", 5e-4, 1e-4, PERSIST),
    "paper: adam fresh + rollout loss": (PAPER, "adam", 5e-4, 1e-4, ROLLOUT),
    "paper: sgd 0.1/0.01": (PAPER, "sgd", 0.1, 0.01, {}),
    "paper: sgd 0.1/0.01 + rollout loss": (PAPER, "sgd", 0.1, 0.01, ROLLOUT),
    "predlast+encfrozen: adam fresh": ("predlast+encfrozen", "adam", 5e-4, 1e-4, {}),
    "predlast+encfrozen: adam persistent": ("predlast+encfrozen", "adam", 5e-4, 1e-4, PERSIST),
    "head: adam fresh": (HEAD, "adam", 5e-4, 1e-4, {}),
    "head: adam persistent": (HEAD, "adam", 5e-4, 1e-4, PERSIST),
    "head: sgd 0.03": (HEAD, "sgd", 0.03, 0.0, {}),
    "head: sgd 0.03 + rollout loss": (HEAD, "sgd", 0.03, 0.0, ROLLOUT),
    "head: sgd 0.1": (HEAD, "sgd", 0.1, 0.0, {}),
    "head: polyak 0.3 to 0.006": (HEAD, "polyak", 0.3, 0.006, {}),
    "head: polyak 1 to 0.006": (HEAD, "polyak", 1.0, 0.006, {}),
}
"""the update rules compared (0.006 = the shipped PushT model's validation loss)"""


def buffer_loss(m, x, p, a, rollout_weight: float = 0.0):
    """Teacher-forced one-step loss on a recent buffer (trunk features x (1, L, F)), + rollout_weight x the
    open-loop error of rolling the whole buffer out from its first frame (stop-gradient targets)."""
    z = torch.cat([m.encoder.proj(x), m.encode_proprio(p)], -1)
    loss = m.sequence_loss(z, a)
    if rollout_weight > 0 and z.shape[1] > 2:
        loss = loss + rollout_weight * F.mse_loss(m.rollout(z[:, :1], None, a)[:, 1:], z[:, 1:].detach())
    return loss


def filled_adapter(model, replay, preset: str, n_chunks: int) -> Adapter:
    """An adapter (U = 0: buffers only) that has observed the first n_chunks chunks."""
    ad = Adapter(model, len(replay.pixels), AdaptConfig(preset=preset, steps=0, gate=0.0))
    for k in range(n_chunks):
        ad.observe(list(range(len(replay.pixels))), replay.transitions(k, model.normalize_actions))
    return ad


def buffers(ad: Adapter, ids: list[int]):
    return (torch.stack(t) for t in zip(*(ad.buffers[e].segments() for e in ids)))


def geometry(model, replay) -> dict:
    """Per adapted tensor: loss, |g|, fresh-Adam first-step length, cos(sign g, g), |W| (means over episodes)."""
    cfg = AdaptConfig(gate=0.0)
    ad, ids = filled_adapter(model, replay, cfg.preset, 5), list(range(len(replay.pixels)))
    x, p, a = buffers(ad, ids)
    grads = ad.weights.map(grad(lambda q, x, p, a: ad.weights.call(q, buffer_loss, x, p, a)), ad.params, x, p, a)
    losses = ad.weights.map(lambda q, x, p, a: ad.weights.call(q, buffer_loss, x, p, a), ad.params, x, p, a)
    out = {"buffer_loss": float(losses.mean())}
    for k, g in grads.items():
        lr = cfg.enc_lr if k.startswith("encoder.") else cfg.pred_lr
        gf = g.flatten(1)
        step = lr * gf / (gf.abs() + ADAM_EPS)
        out[k] = {"n": gf.shape[1], "grad_norm": float(gf.norm(dim=1).mean()),
                  "adam_step_norm": float(step.norm(dim=1).mean()),
                  "cos_sign_grad": float(((gf.abs().sum(1)) / (gf.norm(dim=1) * math.sqrt(gf.shape[1]))).mean()),
                  "weight_norm": float(ad.init[k].norm())}
    return out


def polyak_step(params: dict, grads: dict, loss, target: float, fraction: float) -> None:
    """w -= fraction * max(L - target, 0) / |g|^2 * g per episode: the step that would bring the linearised
    buffer loss down to ``target`` (none when the loss is already there)."""
    g2 = sum(g.flatten(1).pow(2).sum(1) for g in grads.values())
    scale = fraction * (loss - target).clamp_min(0) / g2.clamp_min(1e-12)
    for k, w in params.items():
        w.sub_(grads[k] * scale.view(-1, *([1] * (w.dim() - 1))))


def run_variant(model, replay, refs, frozen, spaces, preset: str, optimizer: str, pred_lr: float, enc_lr: float,
                persistent: bool = False, rollout_weight: float = 0.0) -> dict:
    """The diagnostic's loop with this update rule: score chunk k, then observe it and take one step
    (optimizer "polyak": pred_lr is the fraction of the Polyak step, enc_lr the target loss)."""
    ad, ids = filled_adapter(model, replay, preset, 0), list(range(len(replay.pixels)))
    lrs = {k: enc_lr if k.startswith("encoder.") else pred_lr for k in ad.init}
    state, scratch, E = {}, Scratch(), len(ids)
    loss = lambda q, x, p, a: ad.weights.call(q, buffer_loss, x, p, a, rollout_weight)  # noqa: E731
    errs = []
    for k in range(CHUNKS + 1):
        errs.append(next_chunk_errors(ad.model_for(ids), replay, k, HORIZON, refs, model.cfg.history))
        if k < CHUNKS:
            ad.observe(ids, replay.transitions(k, model.normalize_actions))
            x, p, a = buffers(ad, ids)
            with torch.no_grad():
                grads, value = ad.weights.map(grad_and_value(loss), ad.params, x, p, a, rows=x.shape[1])
                if optimizer == "polyak":
                    polyak_step(ad.params, grads, value, enc_lr, pred_lr)
                    ad.updates = [1] * E
                    continue
                # persistent: Adam moments and bias correction over the episode's MPC steps (steps=2 selects
                # optimizer_step's general path); fresh: a new Adam's first step, as the library does
                optimizer_step(ad.params, grads, lrs, torch.ones(E, dtype=torch.bool), k + 1 if persistent else 1,
                               state if persistent else {}, torch.ones(E), optimizer, 2 if persistent else 1, scratch)
            ad.updates = [1] * E
    return error_curves(errs, spaces, frozen)


def main() -> None:
    set_threads()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="adajepa_mini/checkpoints/pusht.pt")
    ap.add_argument("--seed", type=int, default=100)
    args = ap.parse_args()
    model, payload = load_checkpoint(args.checkpoint)
    split = load_goal_split(default_goal_source(args.checkpoint, payload))
    result = {"checkpoint": args.checkpoint, "seed": args.seed, "chunks": CHUNKS, "horizon": HORIZON}
    for shift in (None, "dark"):
        replay = make_replay(split, "T", EPISODES, CHUNKS + HORIZON, args.seed, shift)
        refs = frozen_references(model, replay)
        spaces = ["frozen", "own"]
        frozen = [next_chunk_errors(model, replay, k, HORIZON, refs, model.cfg.history, own=False)
                  for k in range(CHUNKS + 1)]
        rows = {"frozen": error_curves(frozen, spaces)}
        for name, (preset, opt, pl, el, kw) in VARIANTS.items():
            rows[name] = run_variant(model, replay, refs, frozen, spaces, preset, opt, pl, el, **kw)
        summary = summarise(rows, CHUNKS)
        result[shift or "clean"] = {
            "geometry": geometry(model, replay),
            "optimisers": {n: {k: round(v, 4) for k, v in s.items() if k.endswith("_ratio") and "_last" not in k}
                           for n, s in summary.items() if n != "frozen"}}
    report(f"adaptation_step_{Path(args.checkpoint).stem}_seed{args.seed}", result,
           Path(__file__).resolve().parent / "results")


if __name__ == "__main__":
    main()
