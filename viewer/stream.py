"""Turn the MPC harness's per-step ``StepEvent``s into what the viewer draws (no viser, no browser).

:class:`EpisodeStream` keeps one :class:`AgentTrack` per agent ("frozen", "adaptive"; one episode
each) and answers the drawing questions: executed pusher/block (PushObj) or ball (PointMaze) trajectories,
the planned pusher or ball path,
plot series (latent prediction error per MPC step, cumulative success), the status line, images, and
the JSON of a finished episode. Everything can be asked "as of step k" for the replay slider.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from adajepa_mini.data import FRAMESKIP
from adajepa_mini.mpc import StepEvent

FROZEN, ADAPTIVE = "frozen", "adaptive"
COLOURS = {FROZEN: (31, 119, 180), ADAPTIVE: (214, 39, 40)}
HEX = {FROZEN: "#1f77b4", ADAPTIVE: "#d62728"}


def planned_agent_path(env: Any, state: np.ndarray, raw_actions: np.ndarray) -> np.ndarray:
    """Agent positions (K+1, 2) after each of K raw env actions (K, 2), from ``state``: the pusher in world
    px (PushObj) or the ball in maze coordinates (PointMaze).

    ``env`` (a PushObj or PointMaze env with the episode's physics, e.g. ``oracle.simulator``) is set to
    ``state`` and simulates the actions with its own physics (no rendering): the path the planned actions
    drive in the episode's env (the PushObj pusher is kinematic: the block never pushes back). ``env``'s
    previous state is lost: pass one kept for this purpose.
    """
    env.set_state(np.asarray(state, dtype=np.float64))
    out = [env.get_state()[:2]]
    for a in np.asarray(raw_actions, dtype=np.float64).reshape(-1, 2):
        env.simulate(a)
        out.append(env.get_state()[:2])
    return np.array(out)


def upscale(img: np.ndarray, k: int) -> np.ndarray:
    """Nearest-neighbour upscaling of an HxWx3 image by an integer factor."""
    return img if k == 1 else np.repeat(np.repeat(img, k, axis=0), k, axis=1)


def tile(images: list[np.ndarray], axis: int = 1, gap: int = 2, fill: int = 255) -> np.ndarray:
    """Join equally sized images along ``axis`` (1: side by side, 0: stacked) with a ``gap`` px gutter."""
    parts: list[np.ndarray] = []
    for i, im in enumerate(images):
        if i and gap:
            shape = list(im.shape)
            shape[axis] = gap
            parts.append(np.full(shape, fill, np.uint8))
        parts.append(im)
    return np.concatenate(parts, axis=axis)


@dataclass
class StepView:
    """One agent's MPC step, as the viewer draws it."""

    step: int
    state: np.ndarray
    """true state after the executed chunk (7-D PushObj, 4-D PointMaze)"""
    pred_error: float
    plan_ms: float
    plan_cost: float
    success: bool
    adapt: dict | None
    observation: np.ndarray
    """uint8 observation after the chunk (as the model sees it, shift included)"""
    imagined: np.ndarray
    """(H+1, obs_dim) latents the planner imagined for its chosen plan"""
    planned_xy: np.ndarray
    """(H*5+1, 2) pusher (or ball) path the planned actions drive, from the state before the chunk"""
    imagined_frames: np.ndarray | None = None
    """(H+1, S, S, 3) decoded imagination (None without a decoder)"""
    goal_pixels: np.ndarray | None = None
    """the goal frame as of this step (re-rendered when a visual shift switches on: Shift now)"""

    def to_dict(self) -> dict:
        return {"step": self.step, "state": [float(v) for v in self.state], "pred_error": self.pred_error,
                "plan_ms": self.plan_ms, "plan_cost": self.plan_cost, "success": self.success, "adapt": self.adapt,
                "planned_agent_path": np.round(self.planned_xy, 2).tolist()}


@dataclass
class AgentTrack:
    """One agent's episode so far."""

    name: str
    start_state: np.ndarray
    goal_state: np.ndarray
    goal_pixels: np.ndarray | None = None
    steps: list[StepView] = field(default_factory=list)

    def states(self, upto: int | None = None) -> np.ndarray:
        """(n+1, 7 or 4): the start state then the state after each of the first ``upto`` steps (all: None)."""
        steps = self.steps if upto is None else self.steps[:upto]
        return np.stack([self.start_state] + [s.state for s in steps])

    def agent_xy(self, upto: int | None = None) -> np.ndarray:
        return self.states(upto)[:, 0:2]

    def block_xy(self, upto: int | None = None) -> np.ndarray:
        """PushObj's block positions (PointMaze has no block)."""
        return self.states(upto)[:, 2:4]

    @property
    def solved_at(self) -> int | None:
        """Number of MPC steps after which the episode first succeeded (None: not solved)."""
        return next((i + 1 for i, s in enumerate(self.steps) if s.success), None)


class EpisodeStream:
    """Collects the StepEvents of one viewer run (one episode per agent) and derives what to draw.

    ``model`` and ``path_env`` (optional, together) give the planned path: the model denormalises the
    planned actions and ``path_env``, an env with the episode's physics kept for this (e.g.
    ``oracle.simulator(problem)``; never rendered), simulates them; ``decode`` (optional) maps latents
    (n, obs_dim) to uint8 frames (n, S, S, 3) for the imagination panel.
    """

    def __init__(self, agents: list[str], max_steps: int, model: Any = None,
                 decode: Callable[[np.ndarray], np.ndarray] | None = None, config: dict | None = None,
                 path_env: Any = None):
        if not agents or len(set(agents)) != len(agents):
            raise ValueError(f"agents must be distinct names, got {agents!r}")
        self.agents, self.max_steps, self.model, self.decode = list(agents), int(max_steps), model, decode
        self.config = dict(config or {})
        self.path_env = path_env
        """the env that simulates planned actions for the planned path"""
        self.tracks: dict[str, AgentTrack] = {}
        self.shift_switches: list[dict] = []
        """the visual shifts switched on during the run (Shift now): at (the first MPC step planning on them),
        shift, shift_level"""
        self.finished = False
        self.stopped = False

    # ------------------------------------------------------------------ input
    def begin(self, agent: str, start_state: np.ndarray, goal_state: np.ndarray,
              goal_pixels: np.ndarray | None = None) -> AgentTrack:
        """Start an agent's track before its first step (so the start pose can be drawn)."""
        self._check(agent)
        self.tracks[agent] = AgentTrack(agent, np.asarray(start_state, float), np.asarray(goal_state, float),
                                        goal_pixels)
        return self.tracks[agent]

    def ingest(self, agent: str, event: StepEvent) -> StepView:
        """Record one StepEvent (a batch of one episode) of ``agent``; returns what to draw."""
        self._check(agent)
        if len(event.episodes) != 1:
            raise ValueError(f"the viewer runs one episode per agent, got a batch of {len(event.episodes)}")
        rec = event.episodes[0]
        track = self.tracks.get(agent) or self.begin(agent, rec.start_state, rec.goal_state, event.goal_pixels[0])
        if track.goal_pixels is None:
            track.goal_pixels = event.goal_pixels[0]
        st = rec.steps[-1]
        before = track.states()[-1]
        view = StepView(step=int(st.step), state=np.asarray(st.state, float), pred_error=float(st.pred_error),
                        plan_ms=float(st.plan_ms), plan_cost=float(st.plan_cost), success=bool(st.success),
                        adapt=st.adapt, observation=np.asarray(event.observations[0]["pixels"]),
                        imagined=event.imagined[0].detach().cpu().float().numpy(),
                        planned_xy=self._planned(before, event.plan.actions[0]), goal_pixels=event.goal_pixels[0])
        if self.decode is not None:
            view.imagined_frames = self.decode(view.imagined)
        track.steps.append(view)
        return view

    def _check(self, agent: str) -> None:
        if agent not in self.agents:
            raise ValueError(f"unknown agent {agent!r}; this run has {', '.join(self.agents)}")

    def _planned(self, state: np.ndarray, actions: torch.Tensor) -> np.ndarray:
        if self.model is None or self.path_env is None:
            return state[None, :2].copy()
        with torch.no_grad():
            raw = self.model.denormalize_actions(actions.detach()).reshape(-1, FRAMESKIP, 2).clamp(-1, 1)
        return planned_agent_path(self.path_env, state, raw.reshape(-1, 2).cpu().numpy())

    # ---------------------------------------------------------------- queries
    @property
    def n_steps(self) -> int:
        """MPC steps recorded by the longest-running agent."""
        return max((len(t.steps) for t in self.tracks.values()), default=0)

    def done(self, agent: str) -> bool:
        t = self.tracks.get(agent)
        return t is not None and bool(t.steps) and (t.steps[-1].success or len(t.steps) >= self.max_steps)

    def error_series(self, upto: int | None = None) -> tuple[np.ndarray, ...]:
        """uPlot data: (MPC step 1..n, prediction error of each agent); NaN after an agent has finished."""
        n = self.n_steps if upto is None else min(upto, self.n_steps)
        x = np.arange(1, n + 1, dtype=np.float64)
        ys = []
        for a in self.agents:
            steps = self.tracks[a].steps[:n] if a in self.tracks else []
            y = np.full(n, np.nan)
            y[:len(steps)] = [s.pred_error for s in steps]
            ys.append(y)
        return (x, *ys)

    def success_series(self, upto: int | None = None) -> tuple[np.ndarray, ...]:
        """uPlot data: (MPC step 1..n, cumulative success of each agent: 1 from its first success on)."""
        n = self.n_steps if upto is None else min(upto, self.n_steps)
        x = np.arange(1, n + 1, dtype=np.float64)
        ys = []
        for a in self.agents:
            solved = self.tracks[a].solved_at if a in self.tracks else None
            ys.append((x >= solved).astype(np.float64) if solved is not None else np.zeros(n))
        return (x, *ys)

    def status(self, upto: int | None = None) -> str:
        """One status line: MPC step, plan ms, adapt ms (and the outcome once finished)."""
        n = self.n_steps if upto is None else min(upto, self.n_steps)
        parts = [f"MPC step {n}/{self.max_steps}"]
        for a in self.agents:
            t = self.tracks.get(a)
            if t is None or not t.steps:
                continue
            s = t.steps[min(n, len(t.steps)) - 1]
            item = f"{a}: plan {s.plan_ms:.0f} ms"
            if s.adapt:
                item += f", adapt {s.adapt.get('adapt_ms', 0.0):.1f} ms"
            item += f", err {s.pred_error:.4g}"
            solved = t.solved_at
            if solved is not None and solved <= n:
                item += f", solved at step {solved}"
            parts.append(item)
        for sw in self.shift_switches:
            if n >= sw["at"] - 1:  # pressed after step at - 1; "MPC step at" shows its first frame
                parts.append(f"shift {sw['shift'] or 'none'} from MPC step {sw['at']}")
        if self.finished and upto is None:
            parts.append("stopped" if self.stopped else "finished")
        return " · ".join(parts)

    def frames(self, k: int | None = None, scale: int = 1, strip_scale: int = 1) -> dict[str, np.ndarray | None]:
        """Images at step k (1-based, None: latest): observation, imagination strip, goal (per agent tiled)."""
        obs, imag, goal = [], [], []
        for a in self.agents:
            t = self.tracks.get(a)
            i = 0 if t is None else len(t.steps) if k is None else min(k, len(t.steps))
            if i < 1:
                continue
            s = t.steps[i - 1]
            obs.append(upscale(s.observation, scale))
            if s.imagined_frames is not None:
                imag.append(upscale(tile(list(s.imagined_frames), axis=1), strip_scale))
            g = s.goal_pixels if s.goal_pixels is not None else t.goal_pixels
            if g is not None and not goal:
                goal.append(upscale(g, scale))
        return {"observation": tile(obs) if obs else None, "imagination": tile(imag, axis=0) if imag else None,
                "goal": goal[0] if goal else None}

    def to_json(self) -> dict:
        """The per-step record of the run (for export)."""
        out: dict[str, Any] = {"config": self.config, "max_steps": self.max_steps, "finished": self.finished,
                               "stopped": self.stopped, "shift_switches": self.shift_switches, "agents": {}}
        for a, t in self.tracks.items():
            out["agents"][a] = {"start_state": t.start_state.tolist(), "goal_state": t.goal_state.tolist(),
                                "success": t.solved_at is not None, "solved_at": t.solved_at,
                                "mpc_steps": len(t.steps), "steps": [s.to_dict() for s in t.steps]}
        return _finite(out)


def _finite(obj: Any) -> Any:
    """JSON-safe copy: NaN / inf floats become None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj
