"""Replays for the adaptation diagnostic (:mod:`adajepa_mini.diagnostic`): recorded trajectories as
chunk-boundary observations (one chunk = ``FRAMESKIP`` env steps = one MPC action), in a chosen setting.

The stored states of the held-out split are re-rendered (exactly; re-simulating recorded actions
would not reproduce the contacts) by an env with the shift, its noise seeded per trajectory by
[seed, trajectory]; a shape without stored trajectories is recorded fresh with the exploration policy
(:func:`adajepa_mini.data.record_exploration`) in the physics of the checkpoint's training data. PointMaze is
deterministic, so its trajectories are recorded fresh (:mod:`adajepa_mini.maze_exploration`, seeded like
``collect``) on the maze's layouts directly under the shifted dynamics, rendered by the env.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .data import FRAMESKIP, proprio_from_states, record_exploration
from .envs import PushObjEnv
from .envs.layouts import EVAL_MAZES, MEDIUM_MAZE, diverse_layouts
from .validation import check_choice


@dataclass
class Replay:
    """Chunk-boundary observations of E trajectories: frames 0, 5, 10, ... of each (C chunks, C+1 frames)."""

    pixels: np.ndarray
    """(E, C+1, S, S, 3) uint8 frames as the shifted env renders them"""
    clean: np.ndarray | None
    """(E, C+1, S, S, 3) clean renders of the same states (None without a shift)"""
    proprio: np.ndarray
    """(E, C+1, 4) raw proprio"""
    actions: np.ndarray
    """(E, C, 2 * FRAMESKIP) raw env actions of each chunk"""
    trajectories: list[int]
    """indices into the split they came from"""
    source: str
    """"stored" (a held-out split) or "recorded" (fresh exploration; always for PointMaze)"""

    @property
    def n_chunks(self) -> int:
        return self.actions.shape[1]

    def transitions(self, k: int, normalize: Any) -> list[dict]:
        """Chunk k of every trajectory as ``mpc.run_episodes`` hands it to ``Adapter.observe``."""
        a = normalize(torch.from_numpy(self.actions[:, k]))
        return [{"pixels": (self.pixels[e, k], self.pixels[e, k + 1]), "proprio": (self.proprio[e, k], self.proprio[e, k + 1]),
                 "action": a[e]} for e in range(len(self.pixels))]


def make_replay(split: Any, shape: str, n: int, n_chunks: int, seed: int, shift: str | None = None,
                shift_level: float | None = None, image_size: int = 64, physics: dict | None = None) -> Replay:
    """``n`` trajectories of ``shape`` (drawn by ``seed`` from the split, or recorded fresh under ``physics``
    (PushObj's physics options; None: the defaults) when it has none), ``n_chunks`` chunks each, re-rendered
    with the shift (noise seeded by [seed, trajectory])."""
    steps = n_chunks * FRAMESKIP
    pool = [i for i, s in enumerate(split.shapes) if s == shape] if split is not None else []
    if pool and split.states.shape[1] - 1 < steps:
        raise ValueError(f"the split's trajectories have {split.states.shape[1] - 1} steps; {n_chunks} chunks "
                         f"need {steps}: lower chunks or horizon")
    if pool:
        pick = np.random.default_rng(seed).choice(len(pool), min(n, len(pool)), replace=False)
        trajs, source = sorted(int(pool[j]) for j in pick), "stored"
        states, actions = np.asarray(split.states)[trajs], np.asarray(split.actions)[trajs]
    else:
        rec = record_exploration(shape, n, steps, seed, physics=physics)
        trajs, source, states, actions = list(range(n)), "recorded", rec.states, rec.actions
    t = np.arange(n_chunks + 1) * FRAMESKIP
    env = PushObjEnv(shape=shape, shift=shift, shift_level=shift_level, image_size=image_size)
    pixels, clean = [], []
    for i, st in zip(trajs, states):
        env.reset(seed=int(np.random.SeedSequence([seed, i]).generate_state(1)[0]), options={"state": st[0]})
        pixels.append(np.stack([env.render_state(st[j]) for j in t]))
        if shift:  # the clean frames are kept only to score a shifted replay in the clean latent space
            clean.append(np.stack([env.render_state(st[j], clean=True) for j in t]))
    return Replay(pixels=np.stack(pixels), clean=np.stack(clean) if shift else None,
                  proprio=proprio_from_states(states[:, t]),
                  actions=np.ascontiguousarray(actions[:, :steps].reshape(len(trajs), n_chunks, -1)),
                  trajectories=trajs, source=source)


def make_maze_replay(maze: str, n: int, n_chunks: int, seed: int, mass_scale: float = 1.0,
                     damping_scale: float = 1.0, image_size: int = 64) -> Replay:
    """``n`` PointMaze exploration trajectories of ``n_chunks`` chunks, recorded as ``collect`` records them
    (trajectory i seeded by [seed, i]) round-robin over the layouts of ``maze`` (medium: the medium maze;
    heldout: the 5 held-out layouts) under the shifted dynamics, frames rendered by the env. The physics is
    deterministic and the policy ignores the state, so every shift replays the same actions from the same starts."""
    from .maze_exploration import collect_maze_rollouts

    check_choice("maze", maze, EVAL_MAZES, kind="maze")
    layouts = (MEDIUM_MAZE,) if maze == "medium" else diverse_layouts()[1]
    rec = collect_maze_rollouts(layouts, n, n_chunks * FRAMESKIP, seed, image_size, mass_scale, damping_scale,
                                progress=False)
    t = np.arange(n_chunks + 1) * FRAMESKIP
    return Replay(pixels=np.ascontiguousarray(rec["frames"][:, t]), clean=None,
                  proprio=proprio_from_states(rec["states"][:, t]),
                  actions=np.ascontiguousarray(rec["actions"].reshape(n, n_chunks, -1)),
                  trajectories=list(range(n)), source="recorded")
