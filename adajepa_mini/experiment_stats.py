"""The numbers of an experiment's table rows: success within a step budget with its Wilson interval
(:func:`rate`), the per-step planning and adaptation latency, the replans to success on the problems frozen
and a method both solve, the markdown table of the rows, and cell ids with their seeds folded. Used by
:mod:`adajepa_mini.experiments`, which re-exports these names.
"""
from __future__ import annotations

import re
from typing import Any

import numpy as np

from .evaluation import wilson_interval

REPORT_STEPS = 20
"""the step budget the tables report success within (the curves run on to the episodes' max steps)"""


def success_within(episodes: list[dict], steps: int) -> list[bool]:
    """Per episode: solved within ``steps`` MPC steps."""
    return [bool(e["success"]) and e["mpc_steps"] <= steps for e in episodes]


def rate(hits: list[bool]) -> dict[str, Any]:
    """The success rate of ``hits`` with its 95% Wilson interval, solved and episode counts."""
    k, n = sum(hits), len(hits)
    lo, hi = wilson_interval(k, n)
    return {"success": k / n if n else 0.0, "ci95": [round(lo, 4), round(hi, 4)], "solved": k, "episodes": n}


def _median(xs: list[float]) -> float | None:
    return round(float(np.median(xs)), 2) if xs else None


def latency(episodes: list[dict]) -> dict[str, float | None]:
    """Median ms per MPC step spent planning and adapting (per episode of a batch), and the median MPC steps
    (replans) the solved episodes took."""
    plan = [s["plan_ms"] for e in episodes for s in e["steps"]]
    adapt = [s["adapt"]["adapt_ms"] for e in episodes for s in e["steps"] if s.get("adapt")]
    solved = [e["mpc_steps"] for e in episodes if e["success"]]
    return {"plan_ms": _median(plan), "adapt_ms": _median(adapt), "replans_to_success": _median(solved)}


def replans_both(frozen: list[dict], adapted: list[dict]) -> dict[str, Any]:
    """Median replans to success of frozen and of a method on the problems (seed, index) both solve: a method
    that solves harder problems is not charged for their longer episodes."""
    f = {(e["seed"], e["index"]): e for e in frozen}
    both = [(f[k]["mpc_steps"], e["mpc_steps"]) for e in adapted
            if (k := (e["seed"], e["index"])) in f and e["success"] and f[k]["success"]]
    return {"episodes": len(both), "frozen": _median([b[0] for b in both]), "adapted": _median([b[1] for b in both])}


def table(rows: list[dict], max_steps: int) -> list[str]:
    """The markdown table of an experiment's rows (header first)."""
    report = min(REPORT_STEPS, max_steps)
    lines = [f"| setting | planner | method | success % at {report} steps (95% CI) | at {max_steps} steps | "
             f"only adapted / only frozen at {max_steps} (McNemar p) | plan ms | adapt ms | replans to success "
             "(on the problems frozen and this both solve: frozen -> this, how many) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        a, b = r[f"at{report}"], r[f"at{max_steps}"]
        p = r.get("paired")
        pair = f"{p['only_adapted']} / {p['only_frozen']} (p={p['mcnemar_p']:.2f})" if p else ""
        ms = " | ".join("" if r.get(k) is None else f"{r[k]:g}" for k in ("plan_ms", "adapt_ms", "replans_to_success"))
        both = r.get("replans_both") or {}
        if both.get("episodes"):
            ms += f" ({both['frozen']:g} -> {both['adapted']:g}, {both['episodes']})"
        lines.append(f"| {r['setting']} | {r['planner']} | {r['method']} | {100 * a['success']:.1f} "
                     f"({100 * a['ci95'][0]:.0f}-{100 * a['ci95'][1]:.0f}) | {100 * b['success']:.1f} | {pair} | "
                     f"{ms} |")
    return lines


def seed_groups(ids: list[str]) -> list[str]:
    """Cell ids with their seeds folded, in first-seen order: ``a-s0, a-s1, b-s2`` -> ``a-s{0,1}, b-s2``."""
    seeds: dict[str, list[str]] = {}
    for cid in ids:
        m = re.fullmatch(r"(.*)-s(\d+)", cid)
        base, seed = (m.group(1), m.group(2)) if m else (cid, None)
        seeds.setdefault(base, []).append(seed)
    return [base if s == [None] else f"{base}-s{s[0]}" if len(s) == 1 else f"{base}-s{{{','.join(s)}}}"
            for base, s in seeds.items()]
