"""Looking inside episodes and models for the notebooks: env demos, open-loop imagination, planner
cost histories and what test-time adaptation changed. Numbers and arrays only; the figures that show
them are in :mod:`adajepa_mini.figures`.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch

from .data import FRAMESKIP
from .envs import PushObjEnv, success, wrap_angle

GALLERY_STATE = np.array([150.0, 380.0, 256.0, 256.0, 0.5, 0.0, 0.0])
"""the state every gallery renders (agent, block x, y, angle, agent velocity)"""


# ---------------------------------------------------------------------------------- environments
def observation(shape: str, shift: str | None, seed: int = 0) -> np.ndarray:
    """The first 64 px observation of an env with this shape and shift (for the gallery widget)."""
    obs, _ = PushObjEnv(shape=shape, shift=shift).reset(seed=seed, options={"state": GALLERY_STATE})
    return obs["pixels"]


def push_demo(shape: str = "T", action: Sequence[float] = (0.15, 0.0), steps: int = 40, seed: int = 0) -> dict:
    """Push the block with a constant action from a fixed start; returns states, contacts, frames."""
    env = PushObjEnv(shape=shape)
    start = np.array([120.0, 300.0, 256.0, 256.0, 0.0, 0.0, 0.0])
    obs, info = env.reset(seed=seed, options={"state": start})
    states, contacts, frames = [info["state"]], [], [obs["pixels"]]
    for _ in range(steps):
        obs, _, _, _, info = env.step(np.asarray(action, np.float32))
        states.append(info["state"])
        contacts.append(info["contacts"])
        frames.append(obs["pixels"])
    return {"states": np.array(states), "contacts": np.array(contacts), "frames": np.array(frames),
            "action": list(action), "shape": shape}


def success_examples(goal: np.ndarray = GALLERY_STATE, shape: str = "T") -> list[dict]:
    """States perturbed from a goal (position / angle) with the success verdict of each."""
    cases = [("goal itself", 0, 0, 0), ("block 10 px off", 0, 10, 0), ("block 25 px off", 0, 25, 0),
             ("turned 15 deg", 0, 0, 15), ("turned 25 deg", 0, 0, 25), ("agent 30 px off", 30, 0, 0)]
    out = []
    for name, da, db, dth in cases:
        s = goal.copy()
        s[0] += da
        s[2] += db
        s[4] += math.radians(dth)
        pos = float(np.linalg.norm(s[:4] - goal[:4]))
        out.append({"case": name, "state": s, "pos_err_px": round(pos, 1),
                    "angle_err_deg": round(math.degrees(abs(float(wrap_angle(s[4] - goal[4])))), 1),
                    "success": bool(success(s, goal))})
    return out


def maze_shift_demo(shifts: dict[str, tuple[float, float]], steps: int = 40, seed: int = 0,
                    maze: object = "medium") -> dict:
    """The same smooth random forces (one draw of the exploration policy) from the same start at rest,
    under each named ``(mass_scale, damping_scale)``; returns the layout, the actions (steps, 2) and per
    name the states (steps + 1, 4)."""
    from .envs.pointmaze import PointMazeEnv
    from .maze_exploration import MazeExplorationPolicy, MazePolicyConfig

    policy = MazeExplorationPolicy(MazePolicyConfig(), np.random.default_rng(seed))
    actions = np.stack([policy() for _ in range(steps)])
    start = PointMazeEnv(maze=maze).reset(seed=seed)[1]["state"]
    runs = {}
    for name, (mass, damping) in shifts.items():
        env = PointMazeEnv(maze=maze, mass_scale=mass, damping_scale=damping)
        states = [env.reset(seed=seed, options={"state": start})[1]["state"]]
        states += [env.step(a)[4]["state"] for a in actions]
        runs[name] = np.array(states)
    return {"layout": env.layout, "actions": actions, "states": runs}


def episode_path(record: Any) -> np.ndarray:
    """The states of an episode record: its start, then the state after each executed MPC step."""
    return np.vstack([record.start_state, [s.state for s in record.steps]])


def maze_episode_panels(frozen: Sequence[Any], adapted: Sequence[Any], method: str, n: int) -> list[dict]:
    """Panels for :func:`figures.plot_maze_episode_panels` from paired PointMaze episodes (the same problems,
    frozen and ``method``; EpisodeRecords or their result-file dicts): the episodes only ``method`` solved
    first, then only frozen, then both, then neither (in seed / index order within each), each with the
    maze, the goal and both executed paths from the common start. ``n``: panels, in [1, 24]."""
    from .envs.layouts import MEDIUM_MAZE, diverse_layouts
    from .result_files import episode_record

    if not 1 <= n <= 24:
        raise ValueError(f"panels must be an integer in [1, 24], got {n}")
    as_record = lambda e: episode_record(e if isinstance(e, dict) else e.to_dict())  # noqa: E731
    pairs = [(as_record(f), as_record(a)) for f, a in zip(frozen, adapted, strict=True)]
    order = {(False, True): 0, (True, False): 1, (True, True): 2, (False, False): 3}
    pairs.sort(key=lambda p: order[(p[0]["success"], p[1]["success"])])
    held = diverse_layouts()[1]
    verdict = lambda e: "solved" if e["success"] else "failed"  # noqa: E731
    panels = []
    for f, a in pairs[:n]:
        layout = MEDIUM_MAZE if f["shape"] == "medium" else held[int(f["shape"].removeprefix("heldout"))]
        paths = {name: [e["start_state"]] + e["path"] for name, e in (("frozen", f), (method, a))}
        panels.append({"layout": layout, "goal": f["goal_state"], "paths": paths,
                       "title": f"seed {f['seed']} #{f['index']}: frozen {verdict(f)}, adapted {verdict(a)}"})
    return panels


# -------------------------------------------------------------------------------- world model
@torch.no_grad()
def open_loop_rollout(model: Any, decoder: Any, split: Any, traj: int = 0, start: int = 0, steps: int = 5,
                      frameskip: int = FRAMESKIP) -> dict:
    """Encode 1 real frame, imagine ``steps`` model steps with the recorded actions, decode both."""
    from .data import proprio_from_states
    model.eval()
    t = start + frameskip * np.arange(steps + 1)
    if t[-1] >= split.states.shape[1]:
        raise ValueError(f"trajectory has {split.states.shape[1]} frames; need start + {frameskip * steps} < that")
    pix = torch.from_numpy(np.ascontiguousarray(split.frames[traj, t]))
    prop = torch.from_numpy(proprio_from_states(np.asarray(split.states[traj, t])))
    z_real = model.encode(pix, prop)
    acts = np.asarray(split.actions[traj, start:start + frameskip * steps]).reshape(steps, 2 * frameskip)
    a = model.normalize_actions(torch.from_numpy(acts.astype(np.float32)))[None]
    z_pred = model.rollout(z_real[None, :1], None, a)[0]
    from .model import to_uint8_image
    dec = lambda z: to_uint8_image(decoder(z[:, :model.visual_dim])).numpy()  # noqa: E731
    err = ((z_pred - z_real) ** 2).mean(-1).numpy()
    return {"real": pix.numpy(), "decoded_real": dec(z_real), "decoded_imagined": dec(z_pred), "latent_mse": err,
            "env_steps": (t - start).tolist()}


# -------------------------------------------------------------------------------------- planning
@torch.no_grad()
def start_goal_costs(model: Any, goal: Any, mode: str = "last", alpha: float = 1.0) -> dict[str, float]:
    """Latent cost of the start observation and of the goal observation itself against the goal latent."""
    from .data import proprio_from_states
    from .planning import LatentCost
    env = PushObjEnv(shape=goal.shape)
    enc = lambda s: model.encode(torch.from_numpy(np.array(env.render_state(s)))[None],  # noqa: E731
                                 torch.from_numpy(proprio_from_states(s))[None])
    z_start, z_goal = enc(goal.start_state), enc(goal.goal_state)
    cost = LatentCost(model.visual_dim, mode=mode, alpha=alpha)
    return {"start vs goal": float(cost(z_start[:, None], z_goal)), "goal vs goal": float(cost(z_goal[:, None], z_goal))}


def trace_episode(model: Any, problems: list, mpc: Any, adapter: Any = None) -> dict:
    """Run MPC on ``problems`` and keep, per MPC step, the planner's cost history (PlanResult.history).

    Returns ``{"records": [EpisodeRecord], "history": {episode index: [tensor per step]},
    "imagined": {episode index: [(H+1, D) latents per step]}}``.
    """
    from .mpc import run_episodes
    hist: dict[int, list[np.ndarray]] = {}
    imag: dict[int, list[np.ndarray]] = {}
    records = {}
    for ev in run_episodes(model, problems, mpc, adapter):
        for k, r in enumerate(ev.episodes):
            records[(r.seed, r.index)] = r
            hist.setdefault(r.index, []).append(ev.plan.history[k].detach().cpu().numpy())
            imag.setdefault(r.index, []).append(ev.imagined[k].detach().cpu().numpy())
    return {"records": [records[(p.seed, p.index)] for p in problems], "history": hist, "imagined": imag}


# ------------------------------------------------------------------------------------ adaptation
def adapt_rows(record: Any) -> list[dict]:
    """One row per MPC step of an adapted episode: prediction error, loss before/after, weight change."""
    rows = []
    for s in record.steps:
        a = s.adapt or {}
        rows.append({"MPC step": s.step, "pred error (before update)": round(s.pred_error, 5),
                     "buffer": a.get("buffer"), "loss before": round(a.get("loss_before", float("nan")), 5),
                     "loss after": round(a.get("loss_after", float("nan")), 5),
                     "param change (L2 from start)": round(a.get("param_change", 0.0), 6),
                     "updated": a.get("updated"), "success": s.success})
    return rows


def weight_changes(adapter: Any, episode: int = 0) -> dict[str, dict[str, float]]:
    """Per adapted tensor: L2 change from the frozen value and that change relative to the tensor's norm."""
    out = {}
    cur = adapter.episode_tensors(episode)
    for k, v0 in adapter.init.items():
        d = float(torch.linalg.vector_norm(cur[k] - v0))
        out[k] = {"change": d, "relative": d / max(float(torch.linalg.vector_norm(v0)), 1e-12)}
    return out
