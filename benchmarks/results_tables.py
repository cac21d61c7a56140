"""Markdown tables of evaluation JSONs (the README's result tables come from here).

Usage: python benchmarks/results_tables.py OUT.md RESULT.json [RESULT.json ...]
A RESULT may also be COMPARE.json:METHOD (one method's result inside a ``compare`` JSON).
Each row: method, success % with 95% Wilson interval, per-seed rates, no-op rate, median plan ms,
median final errors; then the goal statistics of the first result's problems and the exact commands.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from adajepa_mini.evaluation import EvalConfig, goal_statistics, make_problems
from adajepa_mini.storage import atomic_write_bytes


def command_of(cfg: dict) -> str:
    parts = ["python -m adajepa_mini evaluate"]
    for key in ("checkpoint", "data", "env", "shape", "shift", "shift_level", "planner", "episodes", "max_steps"):
        if cfg.get(key) is not None:
            parts.append(f"--{key.replace('_', '-')} {cfg[key]}")
    parts.append("--seeds " + ",".join(str(s) for s in cfg["seeds"]))
    adapt = cfg.get("adapt") or {}
    if adapt.get("preset", "frozen") != "frozen":
        parts.append(f"--adapt {adapt['preset']}")
    return " ".join(parts)


def main() -> None:
    out, specs = Path(sys.argv[1]), sys.argv[2:]
    files, results, commands = [], [], []
    for spec in specs:
        path, _, method = spec.partition(":")
        whole = json.loads(Path(path).read_text())
        r = whole["results"][method] if method else whole
        files.append(Path(path))
        results.append(r)
        commands.append(whole.get("command") or f"{command_of(r['config'])} --out {path}")  # compare JSONs record theirs
    lines = ["| method | planner | success % (95% CI) | per seed % | no-op % | plan ms (median) | final pos err px | final angle err rad |",
             "|---|---|---|---|---|---|---|---|"]
    for f, r in zip(files, results):
        lo, hi = r["success_ci95"]
        seeds = ", ".join(f"{100 * v:.0f}" for v in r["per_seed"].values())
        lines.append(f"| {r['label']} ({f.stem}) | {r['config']['planner']} | {100 * r['success_rate']:.1f} "
                     f"({100 * lo:.0f}-{100 * hi:.0f}) | {seeds} | {100 * r['noop_success_rate']:.0f} | "
                     f"{r['plan_ms_median']:.0f} | {r['final_pos_err_median']:.1f} | {r['final_angle_err_median']:.3f} |")
    c = results[0]["config"]
    cfg = EvalConfig(checkpoint=None, data=c["data"], shape=c["shape"], episodes=c["episodes"], seeds=tuple(c["seeds"]),
                     planner="oracle") if c.get("data") else None
    if cfg is not None:
        gs = goal_statistics(make_problems(cfg, c["data"]))
        lines += ["", "Start-to-goal distribution of these episodes: " + ", ".join(f"{k} {v}" for k, v in gs.items())]
    lines += ["", "Commands (each `compare` runs the frozen and the adapted method on the same problems):", ""]
    lines += list(dict.fromkeys(f"- `{c}`" for c in commands))
    text = "\n".join(lines) + "\n"
    atomic_write_bytes(out, text.encode())
    print(text)


if __name__ == "__main__":
    main()
