"""How far do the block's goals move under each goal filter, and how many goals does each filter leave? (issue 17)

Usage: python experiments/shape_goal_sets.py [--data adajepa_mini/checkpoints/pushobj_test.npz]
           [--filters 25:0:0,25:0:0.5] [--episodes 50] [--seeds 0,1,2] [--out results/shape_goals_tuning]
Each filter is ``OFFSET:MIN_MOVE_PX:MIN_TURN_RAD`` (``evaluate --goal-offset --goal-min-block-move
--goal-min-block-turn``). Per filter and block shape of the split:
- ``pool``: :func:`adajepa_mini.data.goal_pool_stats`, the candidate start/goal segments the filter leaves, the
  trajectories they come from and their median / 10th-percentile block move and turn;
- ``goals``: :func:`adajepa_mini.evaluation.goal_statistics` of the goals ``evaluate`` would draw for
  ``--episodes`` x ``--seeds`` (reading goals only: no model, no episode), or ``refused`` with the message
  when the filter leaves fewer candidates than episodes.
Writes ``<out>/goal_sets.json`` and the table ``<out>/goal_sets.md``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # for common.report

from adajepa_mini.data import TooFewGoals, goal_pool_stats, load_goal_split  # noqa: E402
from adajepa_mini.evaluation import EvalConfig, goal_statistics, make_problems  # noqa: E402
from adajepa_mini.storage import atomic_write_bytes  # noqa: E402
from common import report  # noqa: E402

DEFAULT_FILTERS = "25:0:0,25:0:0.5,25:60:0.5,25:0:0.7,40:0:0.7,25:0:2.5"
"""today's goals, the filters measured in docs/shape-goals.md, and one most shapes refuse"""


def parse_filter(text: str) -> tuple[int, float, float]:
    """``OFFSET:MIN_MOVE:MIN_TURN`` -> (offset, px, rad)."""
    offset, move, turn = text.split(":")
    return int(offset), float(move), float(turn)


def goal_sets(data: str, filters: list[tuple[int, float, float]], episodes: int, seeds: tuple[int, ...]) -> list[dict]:
    """One row per (filter, shape of the split): its pool and the statistics of the goals drawn from it."""
    split = load_goal_split(data)
    rows = []
    for offset, move, turn in filters:
        for shape in dict.fromkeys(split.shapes):
            row = {"filter": f"{offset}:{move:g}:{turn:g}",
                   "pool": goal_pool_stats(split, offset, shape, min_block_move=move, min_block_turn=turn)}
            cfg = EvalConfig(checkpoint="unused", data=data, shape=shape, episodes=episodes, seeds=seeds,
                             goal_offset=offset, goal_min_block_move=move, goal_min_block_turn=turn).validate()
            try:
                row["goals"] = goal_statistics(make_problems(cfg, data))
            except TooFewGoals as e:
                row["refused"] = str(e)
            rows.append(row)
    return rows


def markdown(rows: list[dict], episodes: int, seeds: tuple[int, ...]) -> str:
    """The table of ``rows``: pool counts and medians, the drawn goals' medians."""
    lines = [f"| filter (offset:px:rad) | shape | candidates | trajectories | pool move px (median) | pool turn rad "
             f"(median) | goals ({episodes} x {len(seeds)} seeds) move px | turn rad |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p, g = r["pool"], r.get("goals")
        drawn = f"{g['block_move_px_median']:.0f} | {g['block_turn_rad_median']:.2f}" if g else "refused | "
        pool = (f"{p['block_move_px_median']:.0f} | {p['block_turn_rad_median']:.2f}" if p["candidates"]
                else "- | -")
        lines.append(f"| {r['filter']} | {p['shape']} | {p['candidates']} | {p['trajectories']} | {pool} | {drawn} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="adajepa_mini/checkpoints/pushobj_test.npz", help="goal split (dataset or .npz)")
    p.add_argument("--filters", default=DEFAULT_FILTERS, help="comma-separated OFFSET:MIN_MOVE_PX:MIN_TURN_RAD")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--out", default="results/shape_goals_tuning", help="folder of goal_sets.json and .md")
    args = p.parse_args()
    filters = [parse_filter(f) for f in args.filters.split(",")]
    seeds = tuple(int(s) for s in args.seeds.split(","))
    rows = goal_sets(args.data, filters, args.episodes, seeds)
    report("goal_sets", {"data": args.data, "episodes": args.episodes, "seeds": list(seeds), "rows": rows},
           Path(args.out))
    atomic_write_bytes(Path(args.out) / "goal_sets.md", markdown(rows, args.episodes, seeds).encode())


if __name__ == "__main__":
    main()
