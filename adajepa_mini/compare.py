"""Frozen vs adapted on identical start/goal pairs: one JSON, a markdown table and a plot.

``python -m adajepa_mini compare --checkpoint CKPT --shape T --presets predlast+enclast,lora``
"""
from __future__ import annotations

import itertools
import math
from dataclasses import replace
from pathlib import Path
from typing import Any, get_type_hints

import numpy as np

from .checkpoint import load_checkpoint
from .evaluation import EvalConfig, evaluate, goal_source
from .reports import comparison_table, save_comparison_plot
from .result_files import check_result_output, write_result
from .storage import atomic_write_bytes
from .validation import check_names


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


GRID_KEYS = ("lr_scale", "pred_lr", "enc_lr", "steps", "optimizer", "buffer", "every", "stop_grad", "gate", "gate_on",
             "lr_decay", "norm_mode", "norm_momentum", "norm_prior", "norm_blocks",
             "norm_gate", "norm_init")
"""the AdaptConfig fields ``--grid`` may sweep"""
GRID_VALUE_CONTEXT = {"gate_on": {"gate": 1.0}, "norm_momentum": {"norm_mode": "train"},
                      "norm_prior": {"norm_mode": "train"}, "norm_init": {"norm_mode": "train"},
                      "norm_blocks": {"norm_mode": "train"}, "norm_gate": {"norm_mode": "train"}}
"""what a grid value needs to be checked alone (a gate signal means nothing with gate 0, the default; a
statistics knob nothing with norm_mode eval); the
combinations with the other flags are checked by :func:`variants`"""
TRUE_TEXT, FALSE_TEXT = ("1", "true", "yes"), ("0", "false", "no")


def _grid_value(key: str, text: str, hint: Any) -> Any:
    if hint is bool:
        if text.lower() not in TRUE_TEXT + FALSE_TEXT:
            raise ValueError(f"{text!r} is not a boolean ({', '.join(TRUE_TEXT + FALSE_TEXT)})")
        return text.lower() in TRUE_TEXT
    try:
        return hint(text)
    except ValueError:
        raise ValueError(f"{text!r} is not {'an integer' if hint is int else 'a number' if hint is float else 'valid'}")


def parse_grid(items: list[str]) -> dict[str, list]:
    """``["lr_scale=0.3,1,3", "buffer=recent5,none"]`` -> {"lr_scale": [0.3, 1.0, 3.0], ...}, typed like AdaptConfig.

    Refuses unknown keys, a key given twice, empty or duplicate values and values AdaptConfig refuses.
    """
    from .adaptation import AdaptConfig

    hints = get_type_hints(AdaptConfig)
    grid: dict[str, list] = {}
    for item in items:
        key, _, values = item.partition("=")
        key = key.strip().replace("-", "_")
        if key not in GRID_KEYS or not values.strip():
            raise ValueError(f"bad grid entry {item!r}: use KEY=v1,v2 with KEY one of {', '.join(GRID_KEYS)}")
        if key in grid:
            raise ValueError(f"bad grid entry {item!r}: {key} is already swept by another grid entry")
        texts = [v.strip() for v in values.split(",")]
        try:
            if any(not t for t in texts):
                raise ValueError("empty value")
            grid[key] = [_grid_value(key, t, hints[key]) for t in texts]
            for v in grid[key]:
                AdaptConfig(**{**GRID_VALUE_CONTEXT.get(key, {}), key: v}).validate()
        except ValueError as e:
            raise ValueError(f"bad grid values in {item!r}: {e}") from e
        if len(set(map(str, grid[key]))) != len(grid[key]):
            raise ValueError(f"bad grid values in {item!r}: a value is listed more than once")
    return grid


def variants(presets: list[str], adapt_overrides: dict | None = None, grid: dict[str, list] | None = None,
             prefix: str = "") -> dict:
    """Named AdaptConfigs: every preset x every combination of the grid values (validated; ``prefix`` goes
    before the field names in errors).

    Refuses an empty, duplicate or unknown preset, frozen (it always runs) and an override that the grid
    sweeps (it would be ignored).
    """
    from .adaptation import PRESETS, AdaptConfig

    grid, overrides = grid or {}, adapt_overrides or {}
    if isinstance(presets, str):
        raise ValueError(f"presets must be a list of adaptation presets, got {presets!r}")
    if "frozen" in presets:
        raise ValueError("presets: frozen always runs first; list only adaptation presets")
    check_names("presets", list(presets), [p for p in PRESETS if p != "frozen"], kind="adaptation preset")
    default = AdaptConfig()
    for key in grid:
        if key in overrides and overrides[key] != getattr(default, key):
            raise ValueError(f"the grid sweeps {key}, so its setting {overrides[key]!r} would be ignored; give it "
                             "once")
    out = {}
    for p in presets:
        for combo in itertools.product(*grid.values()):
            kw = dict(zip(grid, combo))
            name = " ".join([p] + [f"{k}={v}" for k, v in kw.items()])
            out[name] = AdaptConfig(preset=p, **{**overrides, **kw}).validate(prefix)
    return out


def compare(cfg: EvalConfig, presets: list[str], adapt_overrides: dict | None = None, out: str | None = None,
            progress: bool = True, command: str = "", grid: dict[str, list] | None = None) -> dict[str, Any]:
    """Evaluate frozen and each adaptation preset (x grid) on the same problems; write JSON, markdown and PNG
    to ``out`` (default ``cfg.out``). Options and outputs are checked before any episode runs."""
    from .adaptation import make_adapter_factory

    out = out if out is not None else cfg.out
    adapt_cfgs = variants(presets, adapt_overrides, grid)  # bad knobs fail before any episode runs
    cfg.validate()
    if cfg.mpc.planner == "oracle":
        raise ValueError("mpc.planner: compare needs a world-model planner (cem or gd); the oracle has nothing to "
                         "adapt")
    if out:
        check_result_output(out, companions=(".md", ".png"), kind="compare", overwrite=cfg.overwrite)
    model, payload = load_checkpoint(cfg.checkpoint, device=cfg.device)
    data = goal_source(cfg, payload)
    base = replace(cfg, out=None, data=data)
    results = {"frozen": evaluate(base, model=model, label="frozen", progress=progress)}
    for name, ac in adapt_cfgs.items():
        results[name] = evaluate(base, model=model, adapter_factory=make_adapter_factory(ac), label=name,
                                 progress=progress, extra_config={"adapt": ac.to_dict()})
    pairs = {name: paired(results["frozen"], results[name]) for name in adapt_cfgs}
    max_steps = cfg.mpc.max_steps
    summary = {"config": results["frozen"]["config"], "command": command, "paired": pairs,
               "methods": {k: {kk: vv for kk, vv in r.items() if kk != "episodes"} for k, r in results.items()},
               "pred_error_curves": {k: loss_curve(r, max_steps) for k, r in results.items()},
               "results": results}
    if out:
        path = Path(out)
        write_result(path, summary)
        atomic_write_bytes(path.with_suffix(".md"), comparison_table(results, pairs, command).encode())
        save_comparison_plot(results, summary["pred_error_curves"], max_steps, path.with_suffix(".png"), cfg.title())
    return summary
