"""Frozen vs adapted tables from ``compare`` JSONs (the README's adaptation tables come from here).

Usage: python benchmarks/adaptation_tables.py OUT.md [--clean CLEAN_COMPARE.json] COMPARE.json [...]
One row per (file, adapted method): setting (shape / shift), planner, frozen and adapted success with 95%
Wilson intervals, the delta, the paired counts (episodes only one of them solves) with McNemar's p, the
mean latent prediction error of the executed chunk at the first and last MPC step for both, and, with
--clean, how much the shift costs the frozen model against the clean run. Then each file's command.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from adajepa_mini.storage import atomic_write_bytes


def pct(r: dict) -> str:
    lo, hi = r["success_ci95"]
    return f"{100 * r['success_rate']:.1f} ({100 * lo:.0f}-{100 * hi:.0f})"


def err_span(curve: list) -> str:
    """Mean prediction error at the first and at the last MPC step that still has running episodes."""
    v = [c for c in curve if c is not None]
    return f"{v[0]:.3f} -> {v[-1]:.3f}" if v else ""


def rows_of(path: Path, clean: dict | None) -> list[str]:
    s = json.loads(path.read_text())
    cfg, methods, curves = s["config"], s["methods"], s["pred_error_curves"]
    setting = cfg["shape"] + (f" / {cfg['shift']}" + (f" {cfg['shift_level']:g}" if cfg.get("shift_level") is not None
                                                      else "") if cfg.get("shift") else " (clean)")
    f = methods["frozen"]
    same = clean is not None and clean["config"]["planner"] == cfg["planner"] and cfg.get("shift")
    drop = f"{100 * (f['success_rate'] - clean['methods']['frozen']['success_rate']):+.1f}" if same else ""
    out = []
    for name, a in methods.items():
        if name == "frozen":
            continue
        pr = s["paired"][name]
        out.append(f"| {setting} | {cfg['planner']} | {name} | {pct(f)} | {pct(a)} | "
                   f"{100 * (a['success_rate'] - f['success_rate']):+.1f} | {pr['only_adapted']} / {pr['only_frozen']} "
                   f"(p={pr['mcnemar_p']:.2f}) | {err_span(curves['frozen'])} | {err_span(curves[name])} | {drop} |")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("files", nargs="+")
    p.add_argument("--clean", default=None, help="compare JSON of the clean (unshifted) setting")
    args = p.parse_args()
    clean = json.loads(Path(args.clean).read_text()) if args.clean else None
    lines = ["| setting | planner | adapted | frozen % (95% CI) | adapted % (95% CI) | delta | only adapted / only "
             "frozen (McNemar p) | frozen pred err step 1 -> last | adapted pred err step 1 -> last | frozen drop vs clean |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    files = [Path(f) for f in args.files]
    for f in files:
        lines += rows_of(f, clean)
    means = {}
    for f in files:
        s = json.loads(f.read_text())
        for name, m in s["methods"].items():
            means.setdefault(name, []).append(m["success_rate"])
    lines += ["", "Mean over these rows: " + ", ".join(f"{k} {100 * np.mean(v):.1f}%" for k, v in means.items()),
              "", "Commands:", ""]
    lines += [f"- `{json.loads(f.read_text())['command']}`" for f in files]
    text = "\n".join(lines) + "\n"
    atomic_write_bytes(Path(args.out), text.encode())
    print(text)


if __name__ == "__main__":
    main()
