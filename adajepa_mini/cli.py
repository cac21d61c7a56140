"""Command line: ``python -m adajepa_mini <command> --help``.

Every command's flags are built from its config dataclasses (:mod:`adajepa_mini.config_cli`, CleanRL style):
a flag's name, type, default and help text come from one dataclass field, so each knob is defined once.
Values are checked as they are parsed (finite numbers, well-formed lists) and by the configs' ``validate``
methods before any work; every refusal is one line ``error: argument --flag: ...`` on stderr with exit
code 2, and nothing is written (docs/validation.md).
"""
from __future__ import annotations

import argparse
import importlib
import json
import shlex
import sys
from typing import Any

from . import settings
from .adaptation import GATE_SIGNALS, NORM_MODES, OPTIMIZERS, PRESETS, AdaptConfig
from .compare import GRID_KEYS
from .config_cli import OneLineErrorParser, add_config_args, config_from_args, flag_message, value_parser
from .data import ENVS, CollectConfig
from .decoder import DecoderConfig
from .envs import SHAPES, SHIFTS
from .evaluation import DEFAULT_ADAPT, PLANNERS, EvalConfig
from .model import MODEL_PRESETS
from .objectives import MOMENT_ORDERS
from .planning import COST_MODES
from .recipes import RECIPES, RecipeRun
from .train import LR_SCHEDULES, TrainConfig

COLLECT_RENAMES = {"policy.push_prob": "push-prob"}
"""flags named as before the CLI was built from the configs (the README and results use them)"""
EVAL_RENAMES = {"mpc": ""}
"""``--planner``, ``--max-steps``, ``--cost-mode``, ``--alpha``, ``--cem-samples``, ``--gd-steps``, ..."""
ADAPT_PREFIX = "adapt."
ADAPT_RENAMES = {ADAPT_PREFIX + k: v for k, v in {
    "preset": "adapt", "pred_lr": "pred-lr", "enc_lr": "enc-lr", "lr_scale": "lr-scale", "lr_decay": "lr-decay",
    "optimizer": "optimizer", "buffer": "buffer", "stop_grad": "stop-grad", "gate": "gate", "gate_on": "gate-on",
    "norm_mode": "norm-mode", "norm_momentum": "norm-momentum", "norm_prior": "norm-prior", "norm_blocks": "norm-blocks",
    "norm_gate": "norm-gate", "norm_init": "norm-init", "train_dropout": "train-dropout"}.items()}
"""AdaptConfig flags under their earlier names (``steps`` and ``every`` are ``--adapt-steps``, ``--adapt-every``)"""
ADAPT_SKIP = (ADAPT_PREFIX + "buffer_size",)
"""set through ``--buffer recentN`` / ``hardN``"""
CHOICES = {"env": ENVS, "shape": SHAPES, "shapes": SHAPES, "shift": SHIFTS, "mpc.planner": PLANNERS,
           "mpc.cost_mode": COST_MODES, "preset": MODEL_PRESETS, "lr_schedule": LR_SCHEDULES, "shape_order": MOMENT_ORDERS,
           ADAPT_PREFIX + "preset": PRESETS, ADAPT_PREFIX + "optimizer": OPTIMIZERS, ADAPT_PREFIX + "gate_on": GATE_SIGNALS,
           ADAPT_PREFIX + "norm_mode": NORM_MODES}
"""the valid values listed in each field's help (the configs' validate methods check them)"""


def _adapt_config(args: argparse.Namespace, **fixed: Any) -> AdaptConfig:
    return config_from_args(AdaptConfig, args, ADAPT_PREFIX, skip=ADAPT_SKIP, **fixed)


def cmd_collect(args: argparse.Namespace) -> None:
    from .data import collect

    path = collect(config_from_args(CollectConfig, args), progress=not args.quiet)
    meta = json.loads((path / "meta.json").read_text())  # just written and checked by collect
    print(json.dumps({"dataset": str(path), **meta["summary"]}, indent=2))


def cmd_train(args: argparse.Namespace) -> None:
    from .train import train

    cfg = config_from_args(TrainConfig, args)
    m = train(cfg, progress=not args.quiet)
    last = m["epochs"][-1]
    print(json.dumps({"run": cfg.out, "steps": m["steps"], **last, "probe_r2": m.get("probe_r2")}, indent=2))


def cmd_train_decoder(args: argparse.Namespace) -> None:
    from .decoder import train_decoder

    print(json.dumps(train_decoder(config_from_args(DecoderConfig, args), progress=not args.quiet), indent=2))


def _command_line(args: argparse.Namespace) -> str:
    """The command as typed, quoted so it reruns as it stands (recorded in results)."""
    return "python -m adajepa_mini " + shlex.join(args.argv)


def cmd_evaluate(args: argparse.Namespace) -> None:
    from .adaptation import make_adapter_factory
    from .evaluation import evaluate

    adapt = _adapt_config(args).validate(ADAPT_PREFIX)  # every knob is checked before anything runs
    cfg = config_from_args(EvalConfig, args)
    label = None if adapt.preset == "frozen" or cfg.mpc.planner == "oracle" else adapt.preset
    r = evaluate(cfg, adapter_factory=make_adapter_factory(adapt), label=label, progress=not args.quiet,
                 extra_config={"adapt": adapt.to_dict()}, command=_command_line(args))
    print(json.dumps({k: v for k, v in r.items() if k not in ("episodes", "config")}, indent=2))


def cmd_compare(args: argparse.Namespace) -> None:
    from dataclasses import asdict

    from .compare import compare, parse_grid, variants

    overrides = {k: v for k, v in asdict(_adapt_config(args, preset=AdaptConfig.preset)).items() if k != "preset"}
    grid = parse_grid(args.grid or [])
    variants(list(args.presets), overrides, grid, prefix=ADAPT_PREFIX)  # every knob is checked before anything runs
    cfg = config_from_args(EvalConfig, args)
    out = compare(cfg, list(args.presets), adapt_overrides=overrides, progress=not args.quiet,
                  command=_command_line(args), grid=grid)
    print(json.dumps({"methods": {k: {kk: v[kk] for kk in ("success_rate", "success_ci95", "per_seed")}
                                  for k, v in out["methods"].items()}, "paired": out["paired"]}, indent=2))


def cmd_recipe(args: argparse.Namespace) -> None:
    from .recipes import run_recipe

    print(json.dumps(run_recipe(config_from_args(RecipeRun, args), progress=not args.quiet), indent=2))


def cmd_experiment(args: argparse.Namespace) -> None:
    from .experiments import run_experiment
    from .sweep import sweep_options

    r = run_experiment(args.name, quick=args.quick, out=args.out, progress=not args.quiet,
                       command=_command_line(args), only=args.only, **sweep_options(args))
    print(json.dumps({k: r[k] for k in ("experiment", "cells", "failed")} | {"out": r["out"]}, indent=2))


def _command(sub: Any, name: str, func: Any, quiet: bool = True, **kw: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(name, **kw)
    if quiet:
        p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=func, flags={})
    return p


def _config_args(p: argparse.ArgumentParser, cls: type, **kw: Any) -> None:
    """Add ``cls``'s flags to command ``p`` and record which field each flag sets (to name it in errors)."""
    p.get_default("flags").update(add_config_args(p, cls, choices=CHOICES, **kw))


def _eval_args(p: argparse.ArgumentParser, adapt_skip: tuple[str, ...] = (), eval_skip: tuple[str, ...] = (),
               **adapt_kw: Any) -> None:
    _config_args(p, EvalConfig, rename=EVAL_RENAMES, skip=eval_skip)
    _config_args(p, AdaptConfig, prefix=ADAPT_PREFIX, rename=ADAPT_RENAMES, skip=ADAPT_SKIP + adapt_skip, **adapt_kw)
    p.get_default("flags")[ADAPT_PREFIX + "buffer_size"] = "--buffer"


def build_parser() -> argparse.ArgumentParser:
    p = OneLineErrorParser(prog="python -m adajepa_mini", description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=value_parser(int | None), default=None,
                   help=f"torch threads (default: ${settings.THREADS_ENV} or {settings.DEFAULT_THREADS})")
    sub = p.add_subparsers(dest="command", required=True, metavar="command")

    c = _command(sub, "collect", cmd_collect, help="collect a reward-free offline dataset",
                 description="Collect exploration trajectories and write a dataset directory atomically.")
    _config_args(c, CollectConfig, rename=COLLECT_RENAMES)

    t = _command(sub, "train", cmd_train, help="train a JEPA world model",
                 description="Train the world model; writes model.pt (best validation epoch), last.pt "
                             "(for --resume), metrics.json and loss.png to --out.")
    _config_args(t, TrainConfig)

    d = _command(sub, "train-decoder", cmd_train_decoder, help="train a visualisation decoder on frozen latents",
                 description="Train a decoder from a checkpoint's latents to frames; saves decoder.pt beside it.")
    _config_args(d, DecoderConfig)

    e = _command(sub, "evaluate", cmd_evaluate, help="MPC evaluation on fixed start/goal pairs",
                 description="Run MPC episodes (frozen or test-time adapted world model, or the simulator "
                             "oracle) and write a summary JSON, its episode records and a PNG.")
    _eval_args(e, defaults={ADAPT_PREFIX + "preset": DEFAULT_ADAPT})

    m = _command(sub, "compare", cmd_compare, help="frozen vs adaptation presets on the same start/goal pairs",
                 description="Evaluate frozen and each preset on identical episodes; write a summary JSON, "
                             "episode records, a markdown table and a PNG.")
    _eval_args(m, adapt_skip=(ADAPT_PREFIX + "preset",))
    m.add_argument("--presets", type=value_parser(tuple[str, ...]), default=(AdaptConfig.preset,),
                   help="comma-separated adaptation presets, each compared with frozen: "
                        f"{', '.join(x for x in PRESETS if x != 'frozen')} (default: {AdaptConfig.preset})")
    m.add_argument("--grid", action="append", metavar="KEY=V1,V2",
                   help="sweep an adaptation knob for every preset (repeatable): "
                        f"{', '.join(GRID_KEYS)}; e.g. --grid lr_scale=0.3,1,3")
    m.get_default("flags").update({"presets": "--presets", "grid": "--grid"})

    r = _command(sub, "recipe", cmd_recipe, help="collect + train + decoder in one command",
                 description="Run a named recipe: " + "; ".join(f"{k}: {v.about}" for k, v in RECIPES.items()) + ".")
    r.add_argument("name", choices=list(RECIPES), metavar="name",
                   help="one of: " + ", ".join(RECIPES) + " (see the description above)")
    _config_args(r, RecipeRun, skip=("name",))
    r.get_default("flags")["name"] = "name"

    from .experiments import EXPERIMENTS
    from .sweep import add_sweep_arguments
    x = _command(sub, "experiment", cmd_experiment, help="a paper experiment as a resumable grid on the sweep runner",
                 description="Run (or resume) a named experiment grid and write results/NAME/: "
                             + "; ".join(f"{k}: {v.about}" for k, v in EXPERIMENTS.items())
                             + "; data-scale: PushObj models on K in {1, 2, 4} shapes x 125-500 trajectories per shape, "
                               "frozen vs adapted on seen and unseen shapes.")
    names = [*EXPERIMENTS, "data-scale"]
    x.add_argument("name", choices=names, metavar="name", help="one of: " + ", ".join(names))
    x.add_argument("--quick", action="store_true", help="4 episodes of one seed, 5 MPC steps: a smoke test")
    x.add_argument("--out", default=None, help="output folder (default: results/NAME, or results/NAME-quick)")
    x.add_argument("--only", default=None, metavar="GLOB",
                   help="run only the cells whose id matches this glob (e.g. '*-gd-*'); the table is made from every "
                        "finished cell and says which are not run yet")
    add_sweep_arguments(x)
    x.get_default("flags").update({"name": "name", "workers": "--workers", "ray_address": "--ray-address",
                                   "only": "--only", "reuse": "--reuse"})

    tb = _command(sub, "tables", None, quiet=False, add_help=False,
                  help="markdown tables from result files (python -m adajepa_mini tables --help)")
    tb.add_argument("rest", nargs=argparse.REMAINDER)
    dg = _command(sub, "diagnostic", None, quiet=False, add_help=False,
                  help="next-chunk prediction error of adaptation configs on replayed trajectories "
                       "(python -m adajepa_mini diagnostic --help)")
    dg.add_argument("rest", nargs=argparse.REMAINDER)
    return p


DELEGATED = {"tables": "tables", "diagnostic": "diagnostic"}
"""commands whose arguments a module's own ``main(argv)`` parses"""


def _exit_code(e: SystemExit) -> int:
    return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)


def main(argv: list[str] | None = None) -> int:
    """Run a command; returns the exit code (0, or 2 for refused input, printed as one ``error:`` line)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        if extra and args.command not in DELEGATED:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as e:
        return _exit_code(e)
    args.argv = argv
    try:
        settings.set_threads(args.threads)
        if args.command in DELEGATED:
            module = importlib.import_module(f".{DELEGATED[args.command]}", __package__)
            try:
                return module.main(extra + args.rest)
            except SystemExit as e:
                return _exit_code(e)
        args.func(args)
    except (ValueError, FileExistsError) as e:
        print(f"error: {flag_message(str(e), {'threads': '--threads', **args.flags})}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted (outputs are written atomically: nothing half-written was left)", file=sys.stderr)
        return 130
    return 0
