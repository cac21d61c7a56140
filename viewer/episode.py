"""One viewer run: an episode per agent (frozen, adaptive) on the same start and goal, stepped
alternately through ``mpc.run_episodes`` into an :class:`~viewer.stream.EpisodeStream`.

Stop and Pause act between MPC steps (``mpc.run_episodes`` checks the stop flag too); the spec's
validated ranges bound the work of one step, so a Stop always takes effect within seconds.
"""
from __future__ import annotations

import threading
from typing import Any, Callable

import numpy as np
import torch

from adajepa_mini.adaptation import Adapter
from adajepa_mini.data import Goal, load_goal_split, sample_goals
from adajepa_mini.envs import PushObjEnv
from adajepa_mini.model import to_uint8_image
from adajepa_mini.mpc import Problem, run_episodes
from adajepa_mini.shipped import episode_physics

from .spec import EVAL_EPISODES, GOAL_OFFSET, RunSpec
from .stream import ADAPTIVE, EpisodeStream


class EpisodeRunner:
    """Runs RunSpecs with one world model, goals from ``goal_source`` and an optional decoder, in the physics
    of the checkpoint's training data (:func:`~adajepa_mini.shipped.episode_physics`; without a checkpoint,
    that of the goal source)."""

    def __init__(self, model: Any, goal_source: str, decoder: Any = None, goal_split: Any = None,
                 checkpoint: str | None = None):
        self.model, self.goal_source, self.decoder, self.checkpoint = model, goal_source, decoder, checkpoint
        self._split = goal_split
        self.physics = episode_physics(checkpoint, data=goal_source)

    def goal_split(self) -> Any:
        """The split goals are drawn from (loaded once)."""
        if self._split is None:
            self._split = load_goal_split(self.goal_source)
        return self._split

    def problem(self, spec: RunSpec) -> Problem:
        """The evaluation harness's episode (seed, index) for the spec's shape (a fresh env each call)."""
        goal = sample_goals(self.goal_split(), max(EVAL_EPISODES, spec.index + 1), seed=spec.seed,
                            offset=GOAL_OFFSET, shape=spec.shape)[spec.index]
        env = PushObjEnv(shape=goal.shape, shift=spec.shift, shift_level=spec.shift_level, **self.physics)
        return Problem(seed=spec.seed, index=spec.index, goal=goal, env=env)

    def decode(self, z: np.ndarray) -> np.ndarray:
        """Latents (n, obs_dim) -> uint8 frames (n, S, S, 3) through the decoder."""
        with torch.no_grad():
            x = self.decoder(torch.from_numpy(np.ascontiguousarray(z[..., :self.model.visual_dim])).float())
        return to_uint8_image(x).numpy()

    def run(self, spec: RunSpec, stop: threading.Event, resume: threading.Event,
            on_begin: Callable[[EpisodeStream, Goal], None], on_step: Callable[[EpisodeStream], None]) -> EpisodeStream:
        """Run ``spec`` until every agent is done or ``stop`` is set; waits while ``resume`` is clear.

        ``on_begin(stream, goal)`` runs before the first MPC step, ``on_step(stream)`` after each one.
        """
        problems = {a: self.problem(spec) for a in spec.agents}
        adapters = {a: (Adapter(self.model, 1, spec.adapt) if a == ADAPTIVE else None) for a in spec.agents}
        stream = EpisodeStream(list(spec.agents), spec.max_steps, model=self.model,
                               decode=self.decode if self.decoder is not None else None,
                               config={**spec.to_dict(), "checkpoint": self.checkpoint}, shape=spec.shape)
        goal = next(iter(problems.values())).goal
        for a in spec.agents:
            stream.begin(a, goal.start_state, goal.goal_state)
        on_begin(stream, goal)
        gens = {a: run_episodes(self.model, [problems[a]], spec.mpc(), adapters[a], stop=stop) for a in spec.agents}
        active = list(spec.agents)
        try:
            while active and not stop.is_set():
                for a in list(active):
                    while not resume.wait(0.1) and not stop.is_set():
                        pass
                    if stop.is_set():
                        break
                    event = next(gens[a], None)
                    if event is None:
                        active.remove(a)
                        continue
                    stream.ingest(a, event)
                    if stream.done(a):
                        active.remove(a)
                    on_step(stream)
        finally:
            for g in gens.values():
                g.close()
        stream.stopped = stop.is_set() and any(not stream.done(a) for a in spec.agents)
        stream.finished = True
        return stream
