"""Markdown tables (and the bar chart) of result files: the tables under ``results/`` come from here.

``python -m adajepa_mini.tables evaluations OUT.md RESULT.json[:METHOD] ...``: one row per result (method,
planner, success with 95% Wilson interval, per-seed rates, no-op rate, median plan ms, median final
errors); then the start-to-goal statistics of the first result's episodes and each result's command.
``RESULT.json:METHOD`` is one method of a ``compare`` result.

``python -m adajepa_mini.tables adaptation OUT.md [--clean CLEAN.json] COMPARE.json ...``: one row per
(file, adapted method): setting, planner, frozen and adapted success, the delta, the paired counts with
McNemar's p, the mean latent prediction error of the executed chunk at the first and last MPC step, the
frozen drop against ``--clean``, the share of steps that updated, and the adaptation issue's target for
the row; then each file's command. A bar chart (frozen vs adapted, 95% intervals) is written beside OUT.

``python -m adajepa_mini.tables slim RESULT.json ...``: rewrite old single-file results as summary +
episode sidecar (:mod:`adajepa_mini.result_files`). ``python -m adajepa_mini.tables command RESULT.json``:
print the command that regenerates a result with its per-step traces.
``python -m adajepa_mini.tables maze-paths OUT.png COMPARE.json [--method M] [--panels N]``: PointMaze
trajectory panels (the maze, start, goal, frozen's and M's executed paths on the same episodes).
``python -m adajepa_mini.tables models OUT.md BASE.json NEW.json [BASE.json NEW.json ...]``: two models on
the same episodes: for each pair of compare results that differ only in the checkpoint, one row per method
with both success rates and the episodes only the new / only the base model solved (McNemar's p).

Tables read only the summaries; each ends with the command that made it.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from .adaptation import AdaptConfig
from .envs import UNSEEN_SHAPES
from .evaluation import GOAL_FILTERS, EvalConfig, goal_statistics, make_problems, maze_setting
from .reports import ADAPTED_COLOUR, FROZEN_COLOUR
from .result_files import read_result, rerun_command, slim
from .storage import atomic_write_bytes, atomic_write_figure, check_writable_output, is_project_png

STRONG_SHIFTS = ("blur", "snp1", "snp5", "dark")
"""shifts where the adaptation issue asks for +10 points"""
MULTI_SHAPE_MODELS = ("pushobj",)
"""checkpoint stems of the multi-shape model, on whose seen shapes the paper finds adaptation specialising it
(the adaptation issue's target: >= +5 points; a single-shape model's clean rows: >= frozen - 2)"""
MADE_BY = "Table made by: "


def made_by(argv: Sequence[str]) -> str:
    """The closing line of a table: the command that made it."""
    return f"{MADE_BY}`python -m adajepa_mini.tables {shlex.join(argv)}`"


def pct(r: dict) -> str:
    """Success % with its 95% Wilson interval."""
    lo, hi = r["success_ci95"]
    return f"{100 * r['success_rate']:.1f} ({100 * lo:.0f}-{100 * hi:.0f})"


# -------------------------------------------------------------------------------- evaluations
def load_spec(spec: str) -> tuple[str, dict, str]:
    """``PATH`` or ``PATH:METHOD`` -> (file stem, the method's summary, the command that made it)."""
    path, _, method = spec.partition(":")
    whole = read_result(path)
    if method and method not in whole.get("methods", {}):
        raise ValueError(f"{spec}: no method {method!r}; methods there: {', '.join(whole.get('methods', {})) or 'none'}")
    return Path(path).stem, whole["methods"][method] if method else whole, rerun_command(whole, path)


def start_goal_line(r: dict) -> list[str]:
    """The start-to-goal statistics of a result's episodes (stored, or recomputed from its goal data)."""
    c = r["config"]
    stats = r.get("goal_stats")
    if stats is None and c.get("data") and Path(c["data"]).exists():
        cfg = EvalConfig(checkpoint=None, data=c["data"], shape=c["shape"], episodes=c["episodes"],
                         seeds=tuple(c["seeds"]), goal_offset=c.get("goal_offset", EvalConfig.goal_offset),
                         **{k: c[k] for k in GOAL_FILTERS if k in c})
        stats = goal_statistics(make_problems(cfg, c["data"]))
    if stats is None:
        return []
    return ["", "Start-to-goal distribution of these episodes: " + ", ".join(f"{k} {v}" for k, v in stats.items())]


def evaluations_table(specs: Sequence[str]) -> list[str]:
    """Lines of the one-row-per-result table of ``specs`` (``PATH`` or ``PATH:METHOD``)."""
    loaded = [load_spec(s) for s in specs]
    lines = ["| method | planner | success % (95% CI) | per seed % | no-op % | plan ms (median) | final pos err px | "
             "final angle err rad |", "|---|---|---|---|---|---|---|---|"]
    for stem, r, _ in loaded:
        seeds = ", ".join(f"{100 * v:.0f}" for v in r["per_seed"].values())
        lines.append(f"| {r['label']} ({stem}) | {r['config']['planner']} | {pct(r)} | {seeds} | "
                     f"{100 * r['noop_success_rate']:.0f} | {r['plan_ms_median']:.0f} | {r['final_pos_err_median']:.1f} | "
                     f"{'' if r.get('final_angle_err_median') is None else format(r['final_angle_err_median'], '.3f')} |")
    lines += start_goal_line(loaded[0][1])
    lines += ["", "Commands (each `compare` runs the frozen and the adapted method on the same problems):", ""]
    return lines + list(dict.fromkeys(f"- `{cmd}`" for _, _, cmd in loaded))


# --------------------------------------------------------------------------------- adaptation
def target(cfg: dict, frozen: float, adapted: float) -> str:
    """The adaptation issue's target for this row and whether it is met (clean PushT: >= frozen - 2 points; the
    multi-shape model's seen shapes: >= +5; unseen shapes: >= 1.3x; strong visual shifts: >= +10; PointMaze: the PointMaze issue's:
    the medium maze's frozen model >= 70%, adapted >= frozen under a dynamics shift, unseen layouts +10)."""
    shift, shape, delta = cfg.get("shift"), cfg["shape"], adapted - frozen
    if cfg.get("env") == "pointmaze":
        shifted = cfg.get("mass_scale", 1.0) != 1 or cfg.get("damping_scale", 1.0) != 1
        if cfg.get("maze") == "heldout":
            goal, ok = ">= +10", delta >= 0.10 - 1e-9
        elif shifted:
            goal, ok = ">= frozen", delta >= -1e-9
        else:
            goal, ok = "frozen >= 70%", frozen >= 0.70 - 1e-9
    elif shift in STRONG_SHIFTS:
        goal, ok = ">= +10", delta >= 0.10 - 1e-9
    elif shift is None and shape in UNSEEN_SHAPES:
        goal, ok = ">= 1.3x", adapted >= 1.3 * frozen and delta >= 0
    elif shift is None and Path(cfg.get("checkpoint") or "").stem in MULTI_SHAPE_MODELS:
        goal, ok = ">= +5", delta >= 0.05 - 1e-9
    elif shift is None:
        goal, ok = ">= frozen - 2", delta >= -0.02 - 1e-9
    else:
        goal, ok = ">= frozen", delta >= -1e-9
    return f"{goal}: {'met' if ok else '**MISSED**'}"


def err_span(curve: list) -> str:
    """Mean prediction error at the first and at the last MPC step that still has running episodes."""
    v = [c for c in curve if c is not None]
    return f"{v[0]:.3f} -> {v[-1]:.3f}" if v else ""


def setting_of(cfg: dict) -> str:
    """``T (clean)``, ``T / blur 7``, ``T / dark 0.5 from step 5``, ``PointMaze medium / damping 50``, ..."""
    if cfg.get("env") == "pointmaze":
        return maze_setting(cfg)
    level = f" {cfg['shift_level']:g}" if cfg.get("shift_level") is not None else ""
    level += f" from step {cfg['shift_at']}" if cfg.get("shift_at") else ""
    return cfg["shape"] + (f" / {cfg['shift']}{level}" if cfg.get("shift") else " (clean)")


LABEL_SKIP = ("preset", "custom", "buffer_size", "batched", "chunk_rows")
"""adaptation fields a row label never names (the preset is the name; the rest do not change what is learned)"""


def method_label(name: str, method: dict) -> str:
    """The method's name plus the adaptation settings its run changed from the defaults, e.g.
    ``predlast+enclast (enc_lr 1e-05)``: rows of one preset with other settings stay apart."""
    ran = method.get("config", {}).get("adapt")
    if not ran:
        return name
    default = AdaptConfig(preset=ran["preset"]).to_dict()
    skip = set(LABEL_SKIP)
    if "norm_mode" in ran:  # the mode as it ran (auto resolved); the statistics knobs only where they act
        mode = AdaptConfig(**{k: ran[k] for k in ("preset", "norm_mode")}).resolved_norm_mode()
        ran = {**ran, "norm_mode": mode}
        default["norm_mode"] = AdaptConfig(preset=ran["preset"]).resolved_norm_mode()
        if mode == "eval":
            skip |= {k for k in ran if k.startswith("norm_") and k != "norm_mode"} | {"train_dropout"}
        if ran.get("norm_prior", 0) > 0:
            skip.add("norm_momentum")
    changed = [f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}" for k, v in ran.items()
               if k not in skip and k in default and v != default[k]]
    return f"{name} ({', '.join(changed)})" if changed else name


def adaptation_rows(s: dict, clean: dict | None) -> list[str]:
    """Table rows of one compare summary."""
    cfg, methods, curves = s["config"], s["methods"], s["pred_error_curves"]
    f = methods["frozen"]
    same = (clean is not None and clean["config"]["planner"] == cfg["planner"]
            and (cfg.get("shift") or cfg["shape"] != clean["config"]["shape"]
                 or any(cfg.get(k, 1.0) != 1 for k in ("mass_scale", "damping_scale"))))
    drop = f"{100 * (f['success_rate'] - clean['methods']['frozen']['success_rate']):+.1f}" if same else ""
    out = []
    for name, a in methods.items():
        if name == "frozen":
            continue
        pr = s["paired"][name]
        out.append(f"| {setting_of(cfg)} | {cfg['planner']} | {method_label(name, a)} | {pct(f)} | {pct(a)} | "
                   f"{100 * (a['success_rate'] - f['success_rate']):+.1f} | {pr['only_adapted']} / {pr['only_frozen']} "
                   f"(p={pr['mcnemar_p']:.2f}) | {err_span(curves['frozen'])} | {err_span(curves[name])} | {drop} | "
                   f"{100 * a.get('adapt_update_fraction', 1.0):.1f}% | {target(cfg, f['success_rate'], a['success_rate'])} |")
    return out


def adaptation_table(summaries: Sequence[dict], clean: dict | None) -> list[str]:
    """Lines of the frozen-vs-adapted table of compare summaries (``clean``: the unshifted reference)."""
    lines = ["| setting | planner | adapted | frozen % (95% CI) | adapted % (95% CI) | delta | only adapted / only "
             "frozen (McNemar p) | frozen pred err step 1 -> last | adapted pred err step 1 -> last | frozen drop vs clean "
             "| steps that updated | target |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    means: dict[str, list[float]] = {}
    for s in summaries:
        lines += adaptation_rows(s, clean)
        for name, m in s["methods"].items():
            means.setdefault(method_label(name, m), []).append(m["success_rate"])
    lines += ["", "Mean over these rows: " + ", ".join(f"{k} {100 * np.mean(v):.1f}%" for k, v in means.items()),
              "", "Commands:", ""]
    return lines + [f"- `{s['command']}`" for s in summaries]


def plot_adaptation(summaries: Sequence[dict], path: Path) -> None:
    """Grouped bars: frozen vs the first adapted method per compare summary, with Wilson 95% intervals."""
    from matplotlib.figure import Figure  # no pyplot: never changes a notebook's backend

    fig = Figure(figsize=(max(6.0, 0.9 * len(summaries) + 2), 3.8))
    ax = fig.subplots()
    x = np.arange(len(summaries))
    for j, (label, colour, pick) in enumerate((("frozen", FROZEN_COLOUR, lambda m: m["frozen"]),
                                               ("adapted", ADAPTED_COLOUR,
                                                lambda m: next(v for k, v in m.items() if k != "frozen")))):
        rates = np.array([100 * pick(d["methods"])["success_rate"] for d in summaries])
        ci = np.array([[100 * c for c in pick(d["methods"])["success_ci95"]] for d in summaries])
        ax.bar(x + (j - 0.5) * 0.38, rates, 0.38, color=colour, label=label,
               yerr=np.abs(ci.T - rates), capsize=3, error_kw={"lw": 0.8})
    ax.set_xticks(x, [f"{setting_of(d['config'])}\n{d['config']['planner']}" for d in summaries], fontsize=8)
    ax.set_ylabel("success % (3 seeds x 50, 95% CI)")
    ax.set_title("Frozen vs adapted on the same episodes")
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()  # twice with the one in atomic_write_figure: the committed charts were laid out so
    atomic_write_figure(fig, path)


# ------------------------------------------------------------------------------------------ CLI
def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m adajepa_mini tables", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    e = sub.add_parser("evaluations", help="one row per evaluate result (or compare method)")
    e.add_argument("out", help="markdown file to write")
    e.add_argument("results", nargs="+", help="RESULT.json, or COMPARE.json:METHOD for one method of a compare")
    a = sub.add_parser("adaptation", help="frozen vs adapted, one row per compare result (+ a bar chart PNG)")
    a.add_argument("out", help="markdown file to write (the PNG goes beside it)")
    a.add_argument("results", nargs="+", help="compare JSONs")
    a.add_argument("--clean", default=None, help="compare JSON of the clean (unshifted) setting, or of the "
                   "training shape for shape rows: the frozen drop is measured against it")
    s = sub.add_parser("slim", help="rewrite single-file results as summary + gzip episode sidecar")
    s.add_argument("results", nargs="+")
    c = sub.add_parser("command", help="print the command that regenerates a result with its per-step traces")
    c.add_argument("result")
    n = sub.add_parser("models", help="two checkpoints on the same episodes, method by method (paired counts)")
    n.add_argument("out", help="markdown file to write")
    n.add_argument("results", nargs="+", help="compare JSONs in pairs: BASE NEW [BASE NEW ...]")
    m = sub.add_parser("maze-paths", help="PointMaze trajectory panels: frozen vs one adapted method, same episodes")
    m.add_argument("out", help="PNG file to write")
    m.add_argument("result", help="a PointMaze compare JSON")
    m.add_argument("--method", default=None, help="the adapted method (default: the compare's first)")
    m.add_argument("--panels", type=int, default=6, help="episodes to draw, in [1, 24]")
    return p


def models_table(paths: Sequence[str]) -> list[str]:
    """Rows of ``tables models``: per (base, new) pair of compare results and method, success of each model
    and the paired counts on the episodes both ran (the configs must agree but for the checkpoint)."""
    from .compare import paired

    if len(paths) % 2:
        raise ValueError(f"results: give compare JSONs in (base, new) pairs, got {len(paths)} files")
    lines = ["| setting | planner | method | base % | new % | delta | only new / only base (McNemar p) |",
             "|---|---|---|---|---|---|---|"]
    for base_path, new_path in zip(paths[::2], paths[1::2]):
        base, new = (read_result(p, episodes=True, kind="compare") for p in (base_path, new_path))
        differ = sorted(k for k in set(base["config"]) & set(new["config"])   # (fields newer than a file: skipped)
                        if k not in ("checkpoint", "data", "out", "device") and base["config"][k] != new["config"][k])
        if differ:
            raise ValueError(f"results: {base_path} and {new_path} differ in {', '.join(differ)}, not only the "
                             "checkpoint: their episodes are not the same problems")
        for method in base["results"]:
            if method not in new["results"]:
                continue
            a, b = base["results"][method], new["results"][method]
            pr = paired(a, b)   # "frozen" = base, "adapted" = new
            lines.append(f"| {setting_of(base['config'])} | {base['config']['planner']} | {method} | "
                         f"{100 * a['success_rate']:.1f} | {100 * b['success_rate']:.1f} | "
                         f"{100 * (b['success_rate'] - a['success_rate']):+.1f} | {pr['only_adapted']} / "
                         f"{pr['only_frozen']} (p={pr['mcnemar_p']:.2f}) |")
        checkpoints = f"{base['config']['checkpoint']} vs {new['config']['checkpoint']}"
    return lines + ["", f"Base and new checkpoints: {checkpoints}"]


def maze_panels(result: dict, method: str | None, n: int) -> tuple[list[dict], str]:
    """Panels for :func:`figures.plot_maze_episode_panels` from a PointMaze compare result read with its
    episodes (:func:`inspection.maze_episode_panels`: the episodes only ``method`` solved first)."""
    from .inspection import maze_episode_panels

    if result.get("config", {}).get("env") != "pointmaze" or "results" not in result:
        raise ValueError("result: maze-paths draws a PointMaze compare result (frozen and adapted methods)")
    adapted = [m for m in result["results"] if m != "frozen"]
    method = method or adapted[0]
    if method not in adapted:
        raise ValueError(f"method: {method!r} is not in the result; its adapted methods: {', '.join(adapted)}")
    episodes = [result["results"][m]["episodes"] for m in ("frozen", method)]
    if any("path" not in e for eps in episodes for e in eps):
        raise ValueError("result: its episode records keep no paths (made before paths were recorded); rerun "
                         "its command")
    return maze_episode_panels(*episodes, method, n), method


def is_table_file(path: str | Path) -> bool:
    """A markdown table this module wrote: a text file with its :func:`made_by` line."""
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except (OSError, UnicodeDecodeError):
        return False
    return any(line.startswith(MADE_BY) for line in text.splitlines())


def is_table_figure(path: str | Path) -> bool:
    """A figure a table command may replace: a PNG adajepa-mini wrote, or one matplotlib wrote (the project's
    figures before that mark)."""
    return is_project_png(path, legacy=True)


def check_outputs(args: argparse.Namespace) -> None:
    """Refuse, before any result is read, an output of ``args`` that is not a table (or figure) of ours: tables
    and figures are regenerated in place, anything else at those paths is never replaced."""
    if args.what in ("slim", "command"):
        return
    if args.what == "maze-paths":
        check_writable_output(args.out, "file", True, is_ours=is_table_figure, what="figure (PNG)")
        return
    check_writable_output(args.out, "file", True, is_ours=is_table_file, what="markdown table")
    if args.what == "adaptation":
        check_writable_output(Path(args.out).with_suffix(".png"), "file", True, is_ours=is_table_figure,
                              what="figure (PNG)")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(argv)
    check_outputs(args)
    if args.what == "slim":
        for f in args.results:
            before, after = slim(f)
            print(f"{f}: {before / 1e6:.2f} MB -> {after / 1e6:.2f} MB")
        return 0
    if args.what == "command":
        print(rerun_command(read_result(args.result), args.result))
        return 0
    if args.what == "maze-paths":
        from .figures import plot_maze_episode_panels

        result = read_result(args.result, episodes=True, kind="compare")
        panels, method = maze_panels(result, args.method, args.panels)
        fig = plot_maze_episode_panels(panels, f"{maze_setting(result['config'])}, "
                                               f"{result['config']['planner'].upper()}: frozen vs {method}")
        atomic_write_figure(fig, args.out)
        print(f"wrote {args.out} ({len(panels)} episodes)")
        return 0
    if args.what == "evaluations":
        lines = evaluations_table(args.results)
    elif args.what == "models":
        lines = models_table(args.results)
    else:
        summaries = [read_result(f, kind="compare") for f in args.results]
        lines = adaptation_table(summaries, read_result(args.clean, kind="compare") if args.clean else None)
        plot_adaptation(summaries, Path(args.out).with_suffix(".png"))
    text = "\n".join(lines + ["", made_by(argv)]) + "\n"
    atomic_write_bytes(args.out, text.encode())
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
