"""Frozen vs adapted tables from ``compare`` JSONs (the README's adaptation tables come from here).

Usage: python benchmarks/adaptation_tables.py OUT.md [--clean CLEAN_COMPARE.json] COMPARE.json [...]
One row per (file, adapted method): setting (shape / shift), planner, frozen and adapted success with 95%
Wilson intervals, the delta, the paired counts (episodes only one of them solves) with McNemar's p, the
mean latent prediction error of the executed chunk at the first and last MPC step for both, and, with
--clean, how much the shift costs the frozen model against the clean run, and the adaptation issue's
target for the row (met / MISSED). Then each file's command. A bar chart (frozen vs adapted with 95%
intervals per row) is written beside OUT as a PNG.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from adajepa_mini.envs import UNSEEN_SHAPES
from adajepa_mini.evaluation import ADAPTED_COLOUR, FROZEN_COLOUR
from adajepa_mini.storage import atomic_write_bytes, atomic_write_figure

STRONG_SHIFTS = ("blur", "snp1", "snp5", "dark")  # the issue asks +10 points here


def target(cfg: dict, frozen: float, adapted: float) -> str:
    """The adaptation issue's target for this row and whether it is met."""
    shift, shape, delta = cfg.get("shift"), cfg["shape"], adapted - frozen
    if shift in STRONG_SHIFTS:
        goal, ok = ">= +10", delta >= 0.10 - 1e-9
    elif shift is None and shape in UNSEEN_SHAPES:
        goal, ok = ">= 1.3x", adapted >= 1.3 * frozen and delta >= 0
    else:
        goal, ok = ">= frozen", delta >= -1e-9
    return f"{goal}: {'met' if ok else '**MISSED**'}"


def pct(r: dict) -> str:
    lo, hi = r["success_ci95"]
    return f"{100 * r['success_rate']:.1f} ({100 * lo:.0f}-{100 * hi:.0f})"


def err_span(curve: list) -> str:
    """Mean prediction error at the first and at the last MPC step that still has running episodes."""
    v = [c for c in curve if c is not None]
    return f"{v[0]:.3f} -> {v[-1]:.3f}" if v else ""


def setting_of(cfg: dict) -> str:
    level = f" {cfg['shift_level']:g}" if cfg.get("shift_level") is not None else ""
    return cfg["shape"] + (f" / {cfg['shift']}{level}" if cfg.get("shift") else " (clean)")


def rows_of(s: dict, clean: dict | None) -> list[str]:
    """Table rows of one compare JSON (already loaded)."""
    cfg, methods, curves = s["config"], s["methods"], s["pred_error_curves"]
    setting = setting_of(cfg)
    f = methods["frozen"]
    same = (clean is not None and clean["config"]["planner"] == cfg["planner"]
            and (cfg.get("shift") or cfg["shape"] != clean["config"]["shape"]))
    drop = f"{100 * (f['success_rate'] - clean['methods']['frozen']['success_rate']):+.1f}" if same else ""
    out = []
    for name, a in methods.items():
        if name == "frozen":
            continue
        pr = s["paired"][name]
        out.append(f"| {setting} | {cfg['planner']} | {name} | {pct(f)} | {pct(a)} | "
                   f"{100 * (a['success_rate'] - f['success_rate']):+.1f} | {pr['only_adapted']} / {pr['only_frozen']} "
                   f"(p={pr['mcnemar_p']:.2f}) | {err_span(curves['frozen'])} | {err_span(curves[name])} | {drop} | "
                   f"{100 * a.get('adapt_update_fraction', 1.0):.1f}% | {target(cfg, f['success_rate'], a['success_rate'])} |")
    return out


def plot_rows(data: list[dict], path: Path) -> None:
    """Grouped bars: frozen vs the first adapted method per compare JSON, with Wilson 95% intervals."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(data) + 2), 3.8))
    x = np.arange(len(data))
    for j, (label, colour, pick) in enumerate((("frozen", FROZEN_COLOUR, lambda m: m["frozen"]),
                                               ("adapted", ADAPTED_COLOUR,
                                                lambda m: next(v for k, v in m.items() if k != "frozen")))):
        rates = np.array([100 * pick(d["methods"])["success_rate"] for d in data])
        ci = np.array([[100 * c for c in pick(d["methods"])["success_ci95"]] for d in data])
        ax.bar(x + (j - 0.5) * 0.38, rates, 0.38, color=colour, label=label,
               yerr=np.abs(ci.T - rates), capsize=3, error_kw={"lw": 0.8})
    ax.set_xticks(x, [f"{setting_of(d['config'])}\n{d['config']['planner']}" for d in data], fontsize=8)
    ax.set_ylabel("success % (3 seeds x 50, 95% CI)")
    ax.set_title("Frozen vs adapted on the same episodes")
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    atomic_write_figure(fig, path)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("files", nargs="+")
    p.add_argument("--clean", default=None, help="compare JSON of the clean (unshifted) setting, or of the "
                   "training shape for shape rows: the frozen drop is measured against it")
    args = p.parse_args()
    clean = json.loads(Path(args.clean).read_text()) if args.clean else None
    lines = ["| setting | planner | adapted | frozen % (95% CI) | adapted % (95% CI) | delta | only adapted / only "
             "frozen (McNemar p) | frozen pred err step 1 -> last | adapted pred err step 1 -> last | frozen drop vs clean "
             "| steps that updated | target |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    data = [json.loads(Path(f).read_text()) for f in args.files]
    means: dict[str, list[float]] = {}
    for s in data:
        lines += rows_of(s, clean)
        for name, m in s["methods"].items():
            means.setdefault(name, []).append(m["success_rate"])
    lines += ["", "Mean over these rows: " + ", ".join(f"{k} {100 * np.mean(v):.1f}%" for k, v in means.items()),
              "", "Commands:", ""]
    lines += [f"- `{s['command']}`" for s in data]
    text = "\n".join(lines) + "\n"
    atomic_write_bytes(Path(args.out), text.encode())
    plot_rows(data, Path(args.out).with_suffix(".png"))
    print(text)


if __name__ == "__main__":
    main()
