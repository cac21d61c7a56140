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


def cmd_train(args: argparse.Namespace) -> None:
    from .train import TrainConfig, train

    cfg = TrainConfig(data=args.data, out=args.out, minutes=args.minutes, epochs=args.epochs, steps=args.steps,
                      lr_schedule=args.lr_schedule, preset=args.preset,
                      batch_size=args.batch_size, lr_encoder=args.lr_encoder, lr_predictor=args.lr_predictor,
                      lr_action_proprio=args.lr_action_proprio, seed=args.seed, device=args.device,
                      covariance_weight=args.covariance_weight, variance_weight=args.variance_weight,
                      reconstruction_weight=args.reconstruction_weight, shape_weight=args.shape_weight,
                      shape_order=args.shape_order,
                      resume=args.resume, probe=not args.no_probe)
    m = train(cfg, progress=not args.quiet)
    last = m["epochs"][-1]
    print(json.dumps({"run": args.out, "steps": m["steps"], **last, "probe_r2": m.get("probe_r2")}, indent=2))


def cmd_train_decoder(args: argparse.Namespace) -> None:
    from .decoder import train_decoder

    print(json.dumps(train_decoder(args.checkpoint, data=args.data, out=args.out, epochs=args.epochs,
                                   minutes=args.minutes, seed=args.seed, progress=not args.quiet), indent=2))


def cmd_evaluate(args: argparse.Namespace) -> None:
    from .adaptation import AdaptConfig, make_adapter_factory
    from .evaluation import evaluate

    adapt = AdaptConfig(preset=args.adapt, **_adapt_overrides(args))
    factory = make_adapter_factory(adapt)  # validates the knobs before anything runs
    cfg = _eval_config(args)
    label = None if args.adapt == "frozen" or args.planner == "oracle" else args.adapt
    r = evaluate(cfg, adapter_factory=factory, label=label, progress=not args.quiet,
                 extra_config={"adapt": adapt.to_dict()})
    print(json.dumps({k: v for k, v in r.items() if k not in ("episodes", "config")}, indent=2))


def _adapt_overrides(args: argparse.Namespace) -> dict:
    optional = {k: getattr(args, k) for k in ("pred_lr", "enc_lr", "optimizer", "gate", "gate_on", "lr_decay")}
    return dict(steps=args.adapt_steps, lr_scale=args.lr_scale, buffer=args.buffer, every=args.adapt_every,
                stop_grad=not args.no_stop_grad, **{k: v for k, v in optional.items() if v is not None})


def _eval_config(args: argparse.Namespace):
    from .evaluation import EvalConfig

    return EvalConfig(checkpoint=args.checkpoint, data=args.data, env=args.env, shape=args.shape, shift=args.shift,
                     shift_level=args.shift_level, planner=args.planner, episodes=args.episodes,
                     seeds=tuple(int(s) for s in _csv(args.seeds)), max_steps=args.max_steps, batch=args.batch,
                     cost_mode=args.cost_mode, alpha=args.alpha, out=args.out)


def cmd_compare(args: argparse.Namespace) -> None:
    from .compare import compare, parse_grid

    presets = list(_csv(args.presets))
    cfg = _eval_config(args)
    grid = parse_grid(args.grid or [])
    out = compare(cfg, presets, adapt_overrides=_adapt_overrides(args), out=args.out, progress=not args.quiet,
                  command="python -m adajepa_mini " + " ".join(sys.argv[1:]), grid=grid)
    print(json.dumps({"methods": {k: {kk: v[kk] for kk in ("success_rate", "success_ci95", "per_seed")}
                                  for k, v in out["methods"].items()}, "paired": out["paired"]}, indent=2))


def cmd_recipe(args: argparse.Namespace) -> None:
    from .recipes import run_recipe

    print(json.dumps(run_recipe(args.name, root=args.root, seed=args.seed, ship=args.ship,
                                progress=not args.quiet), indent=2))


def _add_eval_args(v: argparse.ArgumentParser) -> None:
    """Arguments shared by evaluate and compare."""
    v.add_argument("--checkpoint", default=None, help="world-model checkpoint (not needed with --planner oracle)")
    v.add_argument("--data", default=None, help="dataset for the goals (default: the checkpoint's)")
    v.add_argument("--env", default="pushobj", help="environment family (pushobj)")
    v.add_argument("--shape", default="T", help="block shape")
    v.add_argument("--shift", default=None, help="visual shift: blur, snp1, snp5, dark, red_block, red_anchor, red_agent")
    v.add_argument("--shift-level", type=float, default=None, help="shift strength (default: the paper's)")
    v.add_argument("--planner", default="cem", help="cem, gd or oracle")
    v.add_argument("--episodes", type=int, default=50, help="episodes per seed")
    v.add_argument("--seeds", default="0,1,2", help="comma-separated evaluation seeds")
    v.add_argument("--max-steps", type=int, default=20, help="MPC iterations per episode")
    v.add_argument("--batch", type=int, default=50, help="episodes planned together")
    v.add_argument("--cost-mode", default="staged", help="last, all or staged")
    v.add_argument("--alpha", type=float, default=1.0, help="proprio weight of the latent cost")
    v.add_argument("--adapt", default="frozen", help="test-time adaptation preset: frozen, predlast+enclast, "
                   "predfirst+enclast, predfirstlast+enclast, predlast+encfirst, predlast+encfrozen, lora")
    v.add_argument("--adapt-steps", type=int, default=1, help="U: gradient steps per MPC step")
    v.add_argument("--lr-scale", type=float, default=1.0, help="multiplier on both adaptation learning rates")
    v.add_argument("--pred-lr", type=float, default=None, help="adaptation lr outside the image encoder")
    v.add_argument("--enc-lr", type=float, default=None, help="adaptation lr of the image encoder")
    v.add_argument("--buffer", default="recent5", help="adaptation buffer: recentN, hardN or none")
    v.add_argument("--adapt-every", type=int, default=1, help="adapt after every k-th MPC step")
    v.add_argument("--optimizer", default=None, help="adaptation optimizer: adam (default; fresh each MPC step) or sgd")
    v.add_argument("--gate", type=float, default=None,
                   help="surprise gate: update only when the loss chosen by --gate-on exceeds this "
                        "(default 0.05; 0: always, as in the paper)")
    v.add_argument("--gate-on", default=None, help="what the gate looks at: buffer (default; the buffer's loss) "
                                                   "or newest (the newest transition's loss)")
    v.add_argument("--lr-decay", type=float, default=None,
                   help="an episode's n-th update uses lr x this^(n-1) (default 1: constant, as in the paper)")
    v.add_argument("--no-stop-grad", action="store_true", help="let gradients flow through the loss targets")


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

    from .train import TrainConfig
    d = TrainConfig(data="", out="")
    t = sub.add_parser("train", help="train a JEPA world model",
                       description="Train the world model; writes model.pt (best validation epoch), last.pt "
                                   "(for --resume), metrics.json and loss.png to --out.")
    t.add_argument("--data", required=True, help="dataset directory")
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--minutes", type=float, default=None, help="wall-clock budget for training steps")
    t.add_argument("--epochs", type=int, default=None, help="passes over the data (default 1 without --minutes)")
    t.add_argument("--steps", type=int, default=None, help="total optimisation steps (deterministic length)")
    t.add_argument("--lr-schedule", default=d.lr_schedule, help="cosine (warmup + decay) or constant")
    t.add_argument("--preset", default=d.preset, help="model size: default, tiny")
    t.add_argument("--batch-size", type=int, default=d.batch_size, help="windows per step")
    t.add_argument("--lr-encoder", type=float, default=d.lr_encoder, help="encoder learning rate")
    t.add_argument("--lr-predictor", type=float, default=d.lr_predictor, help="predictor learning rate")
    t.add_argument("--lr-action-proprio", type=float, default=d.lr_action_proprio, help="action/proprio encoder lr")
    t.add_argument("--variance-weight", type=float, default=d.variance_weight, help="variance hinge weight")
    t.add_argument("--covariance-weight", type=float, default=d.covariance_weight, help="covariance penalty weight")
    t.add_argument("--reconstruction-weight", type=float, default=d.reconstruction_weight,
                   help="auxiliary pixel reconstruction weight")
    t.add_argument("--shape-weight", type=float, default=d.shape_weight,
                   help="auxiliary block-silhouette moment read-out weight (keeps the block angle in the latent)")
    t.add_argument("--shape-order", type=int, default=d.shape_order,
                   help="highest moment order of the shape read-out: 2, 3 or 4 (4 for 4-fold shapes such as +)")
    t.add_argument("--seed", type=int, default=d.seed, help="seed")
    t.add_argument("--device", default="cpu", help="cpu or cuda")
    t.add_argument("--resume", default=None, help="checkpoint to continue from (RUN/last.pt)")
    t.add_argument("--no-probe", action="store_true", help="skip the linear probes")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("train-decoder", help="train a visualisation decoder on frozen latents",
                       description="Train a decoder from a checkpoint's latents to frames; saves decoder.pt beside it.")
    e.add_argument("--checkpoint", required=True, help="world-model checkpoint (model.pt)")
    e.add_argument("--data", default=None, help="dataset (default: the one the model was trained on)")
    e.add_argument("--out", default=None, help="output file (default: decoder.pt beside the checkpoint)")
    e.add_argument("--epochs", type=int, default=1, help="passes over the training frames")
    e.add_argument("--minutes", type=float, default=None, help="wall-clock budget")
    e.add_argument("--seed", type=int, default=0, help="seed")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=cmd_train_decoder)

    v = sub.add_parser("evaluate", help="MPC evaluation on fixed start/goal pairs",
                       description="Run MPC episodes (frozen or test-time adapted world model, or the simulator oracle) "
                       "and write JSON + PNG.")
    _add_eval_args(v)
    v.add_argument("--out", default=None, help="output JSON (PNG beside it)")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=cmd_evaluate)

    c2 = sub.add_parser("compare", help="frozen vs adaptation presets on the same start/goal pairs",
                        description="Evaluate frozen and each preset on identical episodes; write JSON, markdown, PNG.")
    _add_eval_args(c2)
    c2.add_argument("--presets", default="predlast+enclast", help="comma-separated adaptation presets")
    c2.add_argument("--grid", action="append", metavar="KEY=V1,V2",
                    help="sweep an adaptation knob for every preset (repeatable): lr_scale, pred_lr, enc_lr, "
                         "steps, optimizer, buffer, every, stop_grad, gate, gate_on, lr_decay; e.g. --grid lr_scale=0.3,1,3")
    c2.add_argument("--out", default=None, help="output JSON (.md and .png beside it)")
    c2.add_argument("--quiet", action="store_true", help="no progress bar")
    c2.set_defaults(func=cmd_compare)

    r = sub.add_parser("recipe", help="collect + train + decoder in one command",
                       description="Run a named recipe: quick (<= 10 min PushT), pusht, pushobj (<= 90 min each).")
    r.add_argument("name", help="quick, pusht or pushobj")
    r.add_argument("--root", default=".", help="where data/<name> and runs/<name> go")
    r.add_argument("--seed", type=int, default=0, help="seed")
    r.add_argument("--ship", action="store_true", help="copy the result into adajepa_mini/checkpoints/")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=cmd_recipe)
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
