"""Frozen vs adapted on identical start/goal pairs: one JSON, a markdown table and a plot.

``python -m adajepa_mini compare --checkpoint CKPT --shape T --presets predlast+enclast,lora``
"""
from __future__ import annotations

import itertools
import math
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from .checkpoint import load_checkpoint
from .evaluation import ADAPTED_COLOUR, FROZEN_COLOUR, EvalConfig, default_goal_source, evaluate
from .storage import atomic_write_bytes, atomic_write_figure, atomic_write_json


def mcnemar_p(only_a: int, only_b: int) -> float:
    """Exact two-sided McNemar p-value from the discordant pair counts."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    p = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * p)


def paired(frozen: dict, adapted: dict) -> dict[str, Any]:
    """Episode-by-episode comparison (the same (seed, index) problems)."""
    f = {(e["seed"], e["index"]): e["success"] for e in frozen["episodes"]}
    a = {(e["seed"], e["index"]): e["success"] for e in adapted["episodes"]}
    keys = sorted(set(f) & set(a))
    only_f = sum(f[k] and not a[k] for k in keys)
    only_a = sum(a[k] and not f[k] for k in keys)
    return {"pairs": len(keys), "both": sum(f[k] and a[k] for k in keys), "only_frozen": only_f,
            "only_adapted": only_a, "neither": sum(not f[k] and not a[k] for k in keys),
            "mcnemar_p": mcnemar_p(only_f, only_a)}


def loss_curve(result: dict, max_steps: int) -> list[float | None]:
    """Mean latent prediction error of the executed chunk at each MPC step (over running episodes)."""
    out = []
    for t in range(max_steps):
        v = [e["steps"][t]["pred_error"] for e in result["episodes"] if len(e["steps"]) > t]
        out.append(float(np.mean(v)) if v else None)
    return out


def plot_comparison(results: dict[str, dict], max_steps: int, path: Path, title: str) -> None:
    from matplotlib.figure import Figure  # no pyplot: never changes a notebook's backend
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(11, 3.8))
    ax = fig.subplots(1, 2)
    steps = np.arange(1, max_steps + 1)
    palette = itertools.cycle(["tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
                               "tab:cyan", "tab:green", "tab:gray"])
    for name, r in results.items():
        colour = FROZEN_COLOUR if name == "frozen" else (ADAPTED_COLOUR if len(results) == 2 else next(palette))
        ax[0].plot(steps, 100 * np.array(r["cumulative_success"]), marker=".", color=colour, label=name)
        curve = [np.nan if v is None else v for v in loss_curve(r, max_steps)]
        ax[1].plot(steps, curve, marker=".", color=colour, label=name)
    ax[0].set(xlabel="MPC step", ylabel="cumulative success (%)", title=title, ylim=(0, 100))
    ax[1].set(xlabel="MPC step", ylabel="latent MSE of executed chunk", title="Prediction error while acting")
    for a in ax:
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
        a.grid(alpha=0.3)
        a.legend()
    atomic_write_figure(fig, path)


def markdown_table(results: dict[str, dict], pairs: dict[str, dict], command: str) -> str:
    f = results["frozen"]
    lines = ["| method | success % (95% CI) | per seed | delta vs frozen | only this / only frozen (McNemar p) | adapt ms |",
             "|---|---|---|---|---|---|"]
    for name, r in results.items():
        lo, hi = r["success_ci95"]
        seeds = ", ".join(f"{100 * v:.0f}" for v in r["per_seed"].values())
        delta = "" if name == "frozen" else f"{100 * (r['success_rate'] - f['success_rate']):+.1f}"
        pr = pairs.get(name)
        pair = "" if pr is None else f"{pr['only_adapted']} / {pr['only_frozen']} (p={pr['mcnemar_p']:.2f})"
        ams = r.get("adapt_ms_median")
        lines.append(f"| {name} | {100 * r['success_rate']:.1f} ({100 * lo:.0f}-{100 * hi:.0f}) | {seeds} | {delta} | "
                     f"{pair} | {'' if ams is None else f'{ams:.1f}'} |")
    return "\n".join(lines) + f"\n\nCommand: `{command}`\n"


GRID_KEYS = ("lr_scale", "pred_lr", "enc_lr", "steps", "optimizer", "buffer", "every", "stop_grad", "gate", "gate_on",
             "lr_decay")


def parse_grid(items: list[str]) -> dict[str, list]:
    """``["lr_scale=0.3,1,3", "buffer=recent5,none"]`` -> {"lr_scale": [0.3, 1.0, 3.0], ...}, typed like AdaptConfig."""
    from .adaptation import AdaptConfig

    types = {f.name: type(getattr(AdaptConfig(), f.name)) for f in fields(AdaptConfig)}
    grid: dict[str, list] = {}
    for item in items:
        key, _, values = item.partition("=")
        key = key.strip().replace("-", "_")
        if key not in GRID_KEYS or not values:
            raise ValueError(f"bad grid entry {item!r}: use KEY=v1,v2 with KEY one of {', '.join(GRID_KEYS)}")
        cast = (lambda v: v.lower() in ("1", "true", "yes")) if types[key] is bool else types[key]
        try:
            grid[key] = [cast(v.strip()) for v in values.split(",") if v.strip()]
        except ValueError as e:
            raise ValueError(f"bad grid values in {item!r}: {e}") from e
    return grid


def variants(presets: list[str], adapt_overrides: dict | None = None, grid: dict[str, list] | None = None) -> dict:
    """Named AdaptConfigs: every preset x every combination of the grid values (validated)."""
    from .adaptation import AdaptConfig

    grid = grid or {}
    out = {}
    for p in presets:
        for combo in itertools.product(*grid.values()):
            kw = dict(zip(grid, combo))
            name = " ".join([p] + [f"{k}={v}" for k, v in kw.items()])
            out[name] = AdaptConfig(preset=p, **{**(adapt_overrides or {}), **kw}).validate()
    if "frozen" in out:
        raise ValueError("frozen always runs first; list only adaptation presets")
    return out


def compare(cfg: EvalConfig, presets: list[str], adapt_overrides: dict | None = None, out: str | None = None,
            progress: bool = True, command: str = "", grid: dict[str, list] | None = None) -> dict[str, Any]:
    """Evaluate frozen and each adaptation preset (x grid) on the same problems; write JSON, markdown and PNG."""
    from .adaptation import make_adapter_factory

    adapt_cfgs = variants(presets, adapt_overrides, grid)  # bad knobs fail before any episode runs
    model, payload = load_checkpoint(cfg.checkpoint)
    base = replace(cfg, out=None, data=cfg.data or default_goal_source(cfg.checkpoint, payload))
    results = {"frozen": evaluate(base, model=model, label="frozen", progress=progress)}
    for name, ac in adapt_cfgs.items():
        results[name] = evaluate(base, model=model, adapter_factory=make_adapter_factory(ac), label=name,
                                 progress=progress, extra_config={"adapt": ac.to_dict()})
    pairs = {name: paired(results["frozen"], results[name]) for name in adapt_cfgs}
    summary = {"config": results["frozen"]["config"], "command": command, "paired": pairs,
               "methods": {k: {kk: vv for kk, vv in r.items() if kk != "episodes"} for k, r in results.items()},
               "pred_error_curves": {k: loss_curve(r, cfg.max_steps) for k, r in results.items()},
               "results": results}
    if out:
        path = Path(out)
        atomic_write_json(path, summary, digits=6, indent=1)
        atomic_write_bytes(path.with_suffix(".md"), markdown_table(results, pairs, command).encode())
        plot_comparison(results, cfg.max_steps, path.with_suffix(".png"),
                        f"{cfg.shape}{' / ' + cfg.shift if cfg.shift else ''}, {cfg.planner.upper()}")
    return summary
