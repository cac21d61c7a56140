"""How close is our PushT to the public one (gym-pusht)? The same pushes from the same starts in both (issue 17).

Usage: python experiments/pusht_parity.py --reference-python /tmp/pushtvenv/bin/python [--pushes 300]
gym-pusht is not a project dependency (it needs pymunk 6, we use pymunk 7): install it in a scratch venv,
``python3.11 -m venv /tmp/pushtvenv && /tmp/pushtvenv/bin/pip install gym-pusht``, and pass its python. This
script then runs itself there (``--reference``, importing only gym-pusht and NumPy) on a JSON job.

Each push: a start drawn by our env's ``reset`` (seeded), set in gym-pusht with ``reset_to_state`` (which sets
the block position before its angle, so the block lands elsewhere; that landed state is the start of both
runs); starts where the pusher overlaps the landed block are dropped. The pusher heads for a random point on
the block at a constant relative action of norm in the exploration policy's push-speed range for ``--steps``
env steps. gym-pusht takes absolute targets: it gets the target our env computes from a relative action
(agent position + ACTION_SCALE x action, clamped inside the walls). The pusher is kinematic, so its path is
the same in both (checked: ``agent_end_gap_px_max``). Then our env replays the same actions from the same
start under each physics variant (pusher-block friction 1 or 0, true or lineage inertia). Reported per
variant: the median (and p90) distance between the block's end positions (its local origin, the same point
in both) and the median end-angle gap, over the pushes that moved the reference block more than 1 px.
Writes experiments/results/pusht_parity.json.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
VARIANTS = {"friction 1, true inertia (the shipped models' data)": {"contact_friction": 1.0, "inertia": "true"},
            "friction 1, lineage inertia": {"contact_friction": 1.0, "inertia": "lineage"},
            "friction 0, true inertia (the new default)": {"contact_friction": 0.0, "inertia": "true"},
            "friction 0, lineage inertia": {"contact_friction": 0.0, "inertia": "lineage"}}
MOVED_PX = 1.0
"""a push counts when it moves the reference block's origin more than this"""


# ------------------------------------------------------------------------ the reference side (gym-pusht)
def run_reference(job: dict) -> list[dict | None]:
    """In gym-pusht: per push, the landed start, the constant relative action aimed at the block and the end
    state (None when the pusher overlaps the landed block)."""
    from gym_pusht.envs.pusht import PushTEnv

    env = PushTEnv(obs_type="state")
    lo, hi, scale = job["target_lo"], job["target_hi"], job["action_scale"]
    out: list[dict | None] = []
    for start, (part, fx, fy, speed) in zip(job["starts"], job["draws"]):
        env.reset(options={"reset_to_state": start[:5]})
        shapes = env.block.shapes if isinstance(env.block.shapes, list) else list(env.block.shapes)
        agent = np.array(env.agent.position)
        if min(s.point_query(tuple(agent)).distance for s in shapes) <= job["agent_radius"] + 2:
            out.append(None)
            continue
        landed = [*agent, *env.block.position, env.block.angle]
        verts = np.array([tuple(v) for v in shapes[int(part * len(shapes))].get_vertices()])
        local = verts.min(0) + np.array([fx, fy]) * (verts.max(0) - verts.min(0))
        aim = np.array(env.block.local_to_world(tuple(local))) - agent
        action = aim / np.linalg.norm(aim) * speed
        for _ in range(job["steps"]):
            target = np.clip(np.array(env.agent.position) + scale * action, lo, hi)
            env.step(target)
        out.append({"start": landed, "action": action.tolist(),
                    "end": [*env.agent.position, *env.block.position, env.block.angle]})
    return out


# ------------------------------------------------------------------------------------------- our side
def make_job(pushes: int, steps: int, seed: int) -> dict:
    """Starts from our env's reset and the random draws of each push (which box, where in it, how fast)."""
    from adajepa_mini.data import PolicyConfig
    from adajepa_mini.envs import PushObjEnv
    from adajepa_mini.envs.pushobj import ACTION_SCALE, AGENT_RADIUS, WALL_HI, WALL_LO

    env, rng = PushObjEnv("T", image_size=8), np.random.default_rng(seed)
    starts = [env.reset(seed=seed * 100_000 + i)[1]["state"].tolist() for i in range(pushes)]
    lo, hi = PolicyConfig().push_speed
    draws = np.column_stack([rng.random((pushes, 3)), rng.uniform(lo, hi, pushes)]).tolist()
    return {"starts": starts, "draws": draws, "steps": steps, "action_scale": ACTION_SCALE,
            "target_lo": WALL_LO + AGENT_RADIUS, "target_hi": WALL_HI - AGENT_RADIUS, "agent_radius": AGENT_RADIUS}


def replay_ours(runs: list[dict], steps: int, physics: dict) -> np.ndarray:
    """End states (N, 5: agent x, y, block x, y, angle) of our env replaying each push from its landed start."""
    from adajepa_mini.envs import PushObjEnv

    env, ends = PushObjEnv("T", image_size=8, **physics), []
    for r in runs:
        env.reset(seed=0, options={"state": [*r["start"], 0.0, 0.0]})
        for _ in range(steps):
            env.simulate(r["action"])
        ends.append(env.get_state()[:5])
    return np.array(ends)


def angle_gap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)


def compare(runs: list[dict], steps: int) -> dict:
    """Per physics variant, the block end gap to the reference over the pushes that moved its block."""
    start = np.array([r["start"] for r in runs])
    ref = np.array([r["end"] for r in runs])
    moved = np.linalg.norm(ref[:, 2:4] - start[:, 2:4], axis=1) > MOVED_PX
    q = lambda x, p: round(float(np.percentile(x, p)), 2)  # noqa: E731
    push = np.linalg.norm(ref[:, :2] - start[:, :2], axis=1)
    out = {"pushes_compared": int(moved.sum()), "pushes_total": len(runs),
           "push_length_px_median": q(push[moved], 50),
           "reference_block_move_px_median": q(np.linalg.norm(ref[moved, 2:4] - start[moved, 2:4], axis=1), 50),
           "reference_block_turn_rad_median": q(angle_gap(ref[moved, 4], start[moved, 4]), 50), "variants": {}}
    for name, physics in VARIANTS.items():
        ours = replay_ours(runs, steps, physics)
        gap = np.linalg.norm(ours[moved, 2:4] - ref[moved, 2:4], axis=1)
        out["variants"][name] = {"physics": physics, "block_end_gap_px_median": q(gap, 50),
                                 "block_end_gap_px_p90": q(gap, 90),
                                 "block_angle_gap_rad_median": q(angle_gap(ours[moved, 4], ref[moved, 4]), 50),
                                 "agent_end_gap_px_max": float(np.abs(ours[:, :2] - ref[:, :2]).max())}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reference-python", help="python of a venv with gym-pusht installed")
    p.add_argument("--pushes", type=int, default=300)
    p.add_argument("--steps", type=int, default=20, help="env steps per push (10 Hz)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reference", action="store_true", help="internal: run a JSON job (stdin) in gym-pusht")
    args = p.parse_args()
    if args.reference:
        json.dump(run_reference(json.load(sys.stdin)), sys.stdout)
        return
    if not args.reference_python:
        p.error("--reference-python is required (a venv with gym-pusht; see the docstring)")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # for common.report
    from adajepa_mini.settings import set_threads
    from common import report

    set_threads()
    job = make_job(args.pushes, args.steps, args.seed)
    done = subprocess.run([args.reference_python, __file__, "--reference"], input=json.dumps(job), text=True,
                          capture_output=True, check=True)
    version = subprocess.run([args.reference_python, "-c", "import importlib.metadata as m; print(m.version("
                              "'gym-pusht'), m.version('pymunk'))"], text=True, capture_output=True, check=True)
    runs = [r for r in json.loads(done.stdout) if r is not None]
    import pymunk
    result = {"command": "python experiments/pusht_parity.py --reference-python PY " +
                         f"--pushes {args.pushes} --steps {args.steps} --seed {args.seed}",
              "reference": "gym-pusht {} (pymunk {})".format(*version.stdout.split()), "ours_pymunk": pymunk.version,
              "steps": args.steps, **compare(runs, args.steps)}
    report("pusht_parity", result, RESULTS)


if __name__ == "__main__":
    main()
