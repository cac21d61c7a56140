"""Fast adaptation diagnostic: does an adaptation step improve the prediction of the chunks that follow?

Recorded held-out trajectories are replayed in a chosen setting (PushObj: shape, visual shift; PointMaze: maze,
mass and damping shifts) and fed chunk by chunk (one chunk = ``FRAMESKIP`` env steps = one MPC action, passed
to ``Adapter.observe`` exactly as ``mpc.run_episodes`` passes it) to one :class:`~adajepa_mini.adaptation.Adapter` per adaptation config, all
trajectories batched as episodes. After k adapted chunks (k = 0 .. ``chunks``) the *next* chunk k, which the
adapter has not seen, is scored: the one-step (teacher-forced) latent error of frame k+1 and the planner's
open-loop rollout error over chunks k .. k+horizon-1 (``rollout`` from the last <= history real frames, as
the planner imagines), next to the frozen model. Errors are latent MSEs in these spaces:

- ``frozen``: targets are the frozen encoder's latents of the (shifted) frames, a fixed yardstick;
- ``own``: targets are the adapted model's own latents (what its planner compares against; an adapted
  encoder moves its own targets, so this can fall while the model gets no better);
- ``clean`` (with a shift only): the frozen encoder's latents of the clean render of the same states;
- ``normalised``: the own-space error of the visual part divided by (the mean over trajectories of) the
  error of predicting that nothing moves (the current frame's own latent for every future frame): scale- and
  offset-free, < 1 = the model predicts the motion better than a copy. A shift can squeeze the latents (the
  frozen encoder maps every dark frame to nearly one point) and an adapted encoder can stretch them, which
  makes raw MSEs in different spaces hard to compare.

The replays (the held-out split's stored states re-rendered with the shift, or trajectories recorded fresh,
always for PointMaze: :class:`Replay`, :func:`make_replay`, :func:`make_maze_replay`) are
:mod:`adajepa_mini.replays`, re-exported here. ``python -m adajepa_mini.diagnostic --help``.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .adaptation import AdaptConfig, Adapter
from .compare import parse_grid, variants
from .data import load_goal_split
from .envs import SHAPES
from .envs.shifts import check_shift
from .evaluation import EvalConfig, check_checkpoint_env, check_env_options, maze_setting
from .mpc import MPCConfig
from .replays import Replay, make_maze_replay, make_replay
from .validation import check_number

SPACES = ("frozen", "own", "clean", "normalised")
DEFAULT_HORIZON = MPCConfig().horizon


@dataclass
class DiagnosticConfig:
    """The setting a diagnostic replays (``python -m adajepa_mini.diagnostic``)."""

    checkpoint: str | None = None
    """world-model checkpoint (default: the shipped pusht.pt, or pointmaze.pt with env pointmaze)"""
    data: str | None = None
    """held-out split to replay (dataset dir or states-only .npz; default: the goal set beside the checkpoint;
    pushobj)"""
    env: str = EvalConfig.env
    """environment family: pushobj (stored held-out trajectories) or pointmaze (exploration recorded fresh
    under the dynamics shift)"""
    shape: str = "T"
    """block shape (recorded fresh with the exploration policy when the split holds none; pushobj)"""
    shift: str | None = None
    """visual shift of the replay env (blur, snp1, snp5, dark, red_block, red_anchor, red_agent; pushobj)"""
    shift_level: float | None = None
    """shift strength (None: the paper's level; pushobj)"""
    maze: str = EvalConfig.maze
    """pointmaze: medium (the medium maze) or heldout (the 5 held-out 8x8 layouts, round-robin)"""
    mass_scale: float = EvalConfig.mass_scale
    """pointmaze dynamics shift: ball mass scale (0.2 = the paper's low mass)"""
    damping_scale: float = EvalConfig.damping_scale
    """pointmaze dynamics shift: joint damping scale (20 = the paper's high damping)"""
    trajectories: int = 20
    """trajectories replayed (batched as episodes through each adapter)"""
    chunks: int = 10
    """adapted chunks K: scores are reported after k = 0 .. K chunks"""
    horizon: int = DEFAULT_HORIZON
    """chunks of the open-loop rollout scored after each k (the planner's horizon)"""
    seed: int = 100
    """picks the trajectories and seeds the shift noise (tune on seeds >= 100; evaluation uses 0-2)"""
    out: str | None = None
    """output JSON (.md table and .png figure beside it)"""

    def validate(self) -> "DiagnosticConfig":
        check_env_options(self, ["data", "shape", "shift", "shift_level"],
                          "its trajectories are recorded fresh in the maze")
        if self.shape not in SHAPES:
            raise ValueError(f"unknown shape {self.shape!r}; valid shapes: {', '.join(SHAPES)}")
        check_shift(self.shift, self.shift_level)
        check_number("trajectories", self.trajectories, 1, 10_000, integer=True)
        check_number("chunks", self.chunks, 1, 1_000, integer=True)
        check_number("horizon", self.horizon, 1, 100, integer=True)
        check_number("seed", self.seed, 0, 2**63 - 1, integer=True)
        return self


@torch.no_grad()
def next_chunk_errors(m: Any, replay: Replay, k: int, horizon: int, refs: dict[str, Tensor],
                      history: int, own: bool = True) -> dict[str, Tensor]:
    """Per-trajectory latent MSE (E, horizon) of ``m``'s rollout from the real frames <= k over chunks
    k .. k+horizon-1, against each space's targets (``refs``: frozen latents (E, C+1, D); "own": m's
    encoding of the future frames, or the frozen ones when ``own`` is False, for the frozen model)."""
    lo = max(0, k - history + 1)
    norm = m.normalize_actions
    z_hist = m.encode(torch.from_numpy(replay.pixels[:, lo:k + 1]), torch.from_numpy(replay.proprio[:, lo:k + 1]))
    a = norm(torch.from_numpy(replay.actions))
    pred = m.rollout(z_hist, a[:, lo:k], a[:, k:k + horizon])[:, 1:]
    fut = slice(k + 1, k + horizon + 1)
    z_own = m.encode(torch.from_numpy(replay.pixels[:, fut]), torch.from_numpy(replay.proprio[:, fut])) if own \
        else refs["frozen"][:, fut]
    out = {s: ((pred - (z_own if s == "own" else z[:, fut])) ** 2).mean(-1) for s, z in {**refs, "own": None}.items()}
    vd = m.visual_dim
    out["motion"] = ((z_own - z_hist[:, -1:])[..., :vd] ** 2).mean(-1)  # error of "nothing moves"
    out["normalised"] = ((pred - z_own)[..., :vd] ** 2).mean(-1) / out["motion"].mean(0, keepdim=True)
    return out


def _mean(x: Tensor) -> float:
    return float(x.mean())


def error_curves(errs: list[dict[str, Tensor]], spaces: list[str], ref: list[dict[str, Tensor]] | None = None
                 ) -> dict[str, Any]:
    """Per k: mean one-step and rollout error of each space (from :func:`next_chunk_errors`); with ``ref`` (the
    frozen model's), the share of trajectories whose rollout error is below ref's."""
    out = {"one_step": {s: [_mean(e[s][:, 0]) for e in errs] for s in spaces},
           "rollout": {s: [_mean(e[s]) for e in errs] for s in spaces}}
    if ref is not None:
        out["better"] = {s: [_mean((e[s].mean(1) < r[s].mean(1)).float()) for e, r in zip(errs, ref)] for s in spaces}
    return out


def frozen_references(model: Any, replay: Replay) -> dict[str, Tensor]:
    """The frozen model's latents (E, C+1, D) of the replayed frames ("frozen") and of their clean renders."""
    with torch.no_grad():
        refs = {"frozen": model.encode(torch.from_numpy(replay.pixels), torch.from_numpy(replay.proprio))}
        if replay.clean is not None:
            refs["clean"] = model.encode(torch.from_numpy(replay.clean), torch.from_numpy(replay.proprio))
    return refs


def run_diagnostic(model: Any, replay: Replay, configs: dict[str, AdaptConfig], chunks: int,
                   horizon: int = DEFAULT_HORIZON, progress: bool = False) -> dict[str, Any]:
    """Frozen and every config on the replay: next-chunk errors after k = 0 .. ``chunks`` adapted chunks.

    Per method and k: ``one_step[space]`` (error of frame k+1) and ``rollout[space]`` (mean over the
    ``horizon`` predicted frames), means over trajectories, and ``better[space]`` (share of trajectories
    where the config's rollout error is below frozen's). Configs add per adapted chunk the adapter's
    ``loss_before`` / ``loss_after`` (buffer loss around the update), ``new_loss_before``, ``updated``
    (share of episodes whose weights moved) and ``param_change`` (L2 from the pretrained values; ``_rel``:
    divided by their L2 norm), and per k the ``motion`` of its visual latents over the next chunk relative to
    frozen's (< 1: the adapted encoder squeezes its latents, so its own-space errors fall without the model
    getting better; > 1: it stretches latents a shift had squeezed). The model's weights are never written.
    """
    if chunks + horizon > replay.n_chunks:
        raise ValueError(f"chunks {chunks} + horizon {horizon} exceed the replay's {replay.n_chunks} chunks")
    model.eval()
    history = model.cfg.history
    refs = frozen_references(model, replay)
    spaces = [s for s in SPACES if s in refs or s in ("own", "normalised")]
    E, ids = len(replay.pixels), list(range(len(replay.pixels)))

    def frozen_scores(m: Any) -> list[dict[str, Tensor]]:
        return [next_chunk_errors(m, replay, k, horizon, refs, history, own=False) for k in range(chunks + 1)]

    t0 = time.perf_counter()
    frozen = frozen_scores(model)
    zo = refs["frozen"]
    results: dict[str, Any] = {"frozen": {**error_curves(frozen, spaces), "copy_last": [
        _mean(((zo[:, k + 1] - zo[:, k]) ** 2).mean(-1)) for k in range(chunks + 1)], "seconds": time.perf_counter() - t0}}
    pretrained = {k: v.detach().clone() for k, v in model.state_dict().items()}
    for name, cfg in configs.items():
        t0 = time.perf_counter()
        adapter = Adapter(model, E, cfg)
        norm = math.sqrt(sum(float(v.double().pow(2).sum()) for v in adapter.init.values())) or 1.0
        errs, recs = [], []
        for k in range(chunks + 1):
            errs.append(next_chunk_errors(adapter.model_for(ids), replay, k, horizon, refs, history))
            if k < chunks:  # the adapter sees chunk k only after chunk k was scored
                recs.append(adapter.observe(ids, replay.transitions(k, model.normalize_actions)))
        row = error_curves(errs, spaces, frozen)
        for key in ("loss_before", "loss_after", "new_loss_before", "param_change"):
            row[key] = [float(np.mean([r[key] for r in rs])) for rs in recs]
        row["param_change_rel"] = [v / norm for v in row["param_change"]]
        row["updated"] = [float(np.mean([r["updated"] for r in rs])) for rs in recs]
        row["motion"] = [_mean(e["motion"][:, 0]) / _mean(f["motion"][:, 0]) for e, f in zip(errs, frozen)]
        row.update(adapt=cfg.to_dict(), seconds=time.perf_counter() - t0)
        results[name] = row
        if progress:
            print(f"diagnostic: {name}: {row['seconds']:.1f} s", file=sys.stderr)
    if any(not torch.equal(v, pretrained[k]) for k, v in model.state_dict().items()):
        raise RuntimeError("the diagnostic changed the pretrained weights")  # Adapter must never write them
    return {"chunks": chunks, "horizon": horizon, "spaces": spaces, "trajectories": replay.trajectories,
            "source": replay.source, "methods": results, "summary": summarise(results, chunks)}


def summarise(results: dict[str, Any], chunks: int) -> dict[str, dict[str, float]]:
    """Per method: mean next-chunk error over k = 1 .. chunks and at k = chunks, each space, and the ratio to frozen."""
    f, out = results["frozen"], {}
    for name, r in results.items():
        row = {}
        for metric in ("one_step", "rollout"):
            for s, v in r[metric].items():
                mean, fm = float(np.mean(v[1:])), float(np.mean(f[metric][s][1:]))
                row[f"{metric}_{s}"] = mean
                row[f"{metric}_{s}_ratio"] = mean / fm if fm > 0 else math.nan
                row[f"{metric}_{s}_last_ratio"] = v[chunks] / f[metric][s][chunks] if f[metric][s][chunks] > 0 else math.nan
        if "param_change" in r:
            row.update(param_change=r["param_change"][-1], param_change_rel=r["param_change_rel"][-1],
                       loss_before=float(np.mean(r["loss_before"])), loss_after=float(np.mean(r["loss_after"])),
                       updated=float(np.mean(r["updated"])), motion=r["motion"][chunks],
                       better=float(np.mean(r["better"]["frozen"][1:])))
        out[name] = row
    return out


# ------------------------------------------------------------------------------------------- outputs
def write_outputs(result: dict[str, Any], out: str | Path) -> None:
    """JSON, markdown table (.md) and figure (.png), each written atomically."""
    from .reports import diagnostic_table, save_diagnostic_plot
    from .storage import atomic_write_bytes, atomic_write_json

    path = Path(out)
    atomic_write_json(path, result, digits=5, indent=1)
    atomic_write_bytes(path.with_suffix(".md"), diagnostic_table(result).encode())
    save_diagnostic_plot(result, path.with_suffix(".png"))


# ---------------------------------------------------------------------------------------- command line
def parse_variant(text: str) -> tuple[str, dict]:
    """``"predlast+encfrozen optimizer=sgd pred_lr=0.5"`` -> (preset, overrides), typed like AdaptConfig."""
    preset, *items = text.split()
    custom = [i.partition("=")[2] for i in items if i.startswith("custom=")]
    grid = parse_grid([i for i in items if not i.startswith("custom=")])
    if any(len(v) != 1 for v in grid.values()) or len(custom) > 1:
        raise ValueError(f"bad variant {text!r}: one value per KEY=VALUE (use --grid for sweeps)")
    kw = {k: v[0] for k, v in grid.items()}
    if custom:  # the parameter-name patterns of preset custom, comma-separated
        kw["custom"] = tuple(p for p in custom[0].split(",") if p)
    return preset, kw


def build_configs(presets: list[str], base: AdaptConfig, grid: dict[str, list], variant_texts: list[str]) -> dict:
    """Named configs: every preset x the grid, then each variant, all on top of ``base`` (validated)."""
    over = {k: v for k, v in asdict(base).items() if k != "preset" and k not in grid}  # the grid sets its own
    presets = [p for p in presets if p != "frozen"]
    out = variants(presets, over, grid) if presets or not variant_texts else {}
    for text in variant_texts:
        preset, kw = parse_variant(text)
        out[text] = replace(base, preset=preset, **kw).validate()
    return out


def run(cfg: DiagnosticConfig, configs: dict[str, AdaptConfig], command: str = "", progress: bool = False) -> dict:
    """Load the checkpoint and the split, replay the setting, run the diagnostic and write its outputs."""
    from .checkpoint import load_checkpoint
    from .shipped import ShippedBundle, default_goal_source, episode_physics

    cfg.validate()
    ckpt = cfg.checkpoint or str(ShippedBundle("pusht" if cfg.env == "pushobj" else "pointmaze").checkpoint)
    model, payload = load_checkpoint(ckpt)
    check_checkpoint_env(replace(cfg, checkpoint=ckpt), payload)
    n_chunks = cfg.chunks + cfg.horizon
    if cfg.env == "pointmaze":
        replay = make_maze_replay(cfg.maze, cfg.trajectories, n_chunks, cfg.seed, cfg.mass_scale, cfg.damping_scale,
                                  model.cfg.image_size)
        what = maze_setting(asdict(cfg))
    else:
        split = load_goal_split(cfg.data or default_goal_source(ckpt, payload))
        replay = make_replay(split, cfg.shape, cfg.trajectories, n_chunks, cfg.seed, cfg.shift,
                             cfg.shift_level, model.cfg.image_size, physics=episode_physics(ckpt, payload))
        shift = f"{cfg.shift}{'' if cfg.shift_level is None else ' ' + str(cfg.shift_level)}" if cfg.shift else "clean"
        what = f"shape {cfg.shape}, {shift}"
    result = run_diagnostic(model, replay, configs, cfg.chunks, cfg.horizon, progress)
    result = {"setting": f"{Path(ckpt).name}, {what}, {len(replay.trajectories)} {replay.source} "
                         f"trajectories, seed {cfg.seed}", "command": command, "config": asdict(cfg), **result}
    if cfg.out:
        write_outputs(result, cfg.out)
    return result


def build_parser() -> argparse.ArgumentParser:
    from .config_cli import add_config_args

    p = argparse.ArgumentParser(prog="python -m adajepa_mini diagnostic", description=__doc__.splitlines()[0])
    add_config_args(p, DiagnosticConfig)
    p.add_argument("--configs", default="predlast+enclast",
                   help="comma-separated adaptation presets (frozen always runs as the reference)")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="sweep an adaptation knob for every preset (repeatable), e.g. --grid lr_scale=0.1,1")
    p.add_argument("--variant", action="append", default=[], metavar="'PRESET KEY=V ...'",
                   help="one more config: a preset and its overrides, e.g. --variant 'predlast+encfrozen optimizer=sgd'")
    add_config_args(p, AdaptConfig, prefix="adapt.", skip=("adapt.preset",),
                    defaults={"adapt.gate": 0.0})  # the diagnostic scores the paper's loop: every step updates
    p.add_argument("--threads", type=int, default=None, help="torch threads (default $ADAJEPA_THREADS or 1)")
    p.add_argument("--quiet", action="store_true", help="no per-config timing lines")
    return p


def main(argv: list[str] | None = None) -> int:
    """Command line; returns the exit code (2 with ``error: ...`` for bad input)."""
    from . import settings
    from .config_cli import config_from_args

    args = build_parser().parse_args(argv)
    settings.set_threads(args.threads)
    try:
        cfg = config_from_args(DiagnosticConfig, args)
        base = config_from_args(AdaptConfig, args, prefix="adapt.", skip=("adapt.preset",))
        configs = build_configs([s.strip() for s in args.configs.split(",") if s.strip()], base,
                                parse_grid(args.grid), args.variant)
        cmd = "python -m adajepa_mini diagnostic " + " ".join(argv if argv is not None else sys.argv[1:])
        result = run(cfg, configs, command=cmd, progress=not args.quiet)
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from .reports import diagnostic_table

    print(diagnostic_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
