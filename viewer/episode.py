"""One viewer run: an episode per agent (frozen, adaptive) on the same start and goal, stepped
alternately through ``mpc.run_episodes`` into an :class:`~viewer.stream.EpisodeStream`.

The episode (seed, index) is the evaluation harness's: PushObj goals from ``data.sample_goals`` on the
bundle's goal split, in the physics of the checkpoint's training data (``Bundle.physics``); PointMaze
problems from ``evaluation.maze_problems`` (the maze's goal generator, the env under the spec's mass and
damping scales). Stop and Pause act between MPC steps (``mpc.run_episodes`` checks the stop flag too);
the spec's validated ranges bound the work of one step, so a Stop always takes effect within seconds.
Shift now (:meth:`EpisodeRunner.shift_now`) acts between MPC steps too, on every agent at the same step.
"""
from __future__ import annotations

import threading
from dataclasses import asdict
from typing import Any, Callable

import numpy as np
import torch

from adajepa_mini.adaptation import Adapter
from adajepa_mini.data import sample_goals
from adajepa_mini.envs import PushObjEnv
from adajepa_mini.envs.shifts import check_shift
from adajepa_mini.evaluation import EvalConfig, maze_problems, model_image_size
from adajepa_mini.model import to_uint8_image
from adajepa_mini.mpc import Problem, ShiftSwitch, run_episodes
from adajepa_mini.oracle import simulator

from .bundle import Bundle
from .spec import ENV_LABELS, EVAL_EPISODES, GOAL_OFFSET, RunSpec, check_choice
from .stream import ADAPTIVE, EpisodeStream


class EpisodeRunner:
    """Runs RunSpecs with one bundle (world model, goals, optional decoder) per environment family."""

    def __init__(self, bundles: dict[str, Bundle]):
        if not bundles:
            raise ValueError("the viewer needs at least one world model")
        self.bundles = dict(bundles)
        self.problems: dict[str, Problem] = {}
        """the running (or last) run's episode of each agent"""
        self._shift_lock = threading.Lock()
        self._pending_shift: tuple[str | None, float | None] | None = None

    def shift_now(self, shift: str | None, level: float | None = None) -> None:
        """Switch the running PushObj episode's camera to ``shift`` (None: clean) at its next MPC step, for
        every agent at the same step (applied by :meth:`run` before the next round of steps).

        The next step's chunk returns the first shifted frame and the goal frame is re-rendered with it: the
        step after it is the first to plan on both (a ``mpc.ShiftSwitch`` at that step, as ``evaluate
        --shift-at``). The caller checks that a PushObj episode runs; the shift and level are checked here.
        """
        check_shift(shift, level)
        with self._shift_lock:
            self._pending_shift = (shift, level)

    def _take_shift(self) -> tuple[str | None, float | None] | None:
        with self._shift_lock:
            pending, self._pending_shift = self._pending_shift, None
        return pending

    def bundle(self, spec: RunSpec) -> Bundle:
        """The bundle that plays ``spec`` (ValueError if this viewer has no model of its family, or the
        model does not play the spec's maze)."""
        b = self.bundles.get(spec.env_key)
        if b is None:
            offered = ", ".join(ENV_LABELS[k] for k in self.bundles)
            raise ValueError(f"environment must be one of {offered} (the families this viewer has a model "
                             f"of); got {spec.env!r}")
        if b.env == "pointmaze":
            check_choice(f"maze (what {b.checkpoint.name} plays)", spec.maze, b.mazes)
        return b

    def problem(self, spec: RunSpec) -> Problem:
        """The evaluation harness's episode (seed, index) for the spec (a fresh env each call): (seed, index)
        names the same episode as ``evaluate`` with its default episodes per seed."""
        b = self.bundle(spec)
        n = max(EVAL_EPISODES, spec.index + 1)
        if b.env == "pointmaze":
            cfg = EvalConfig(checkpoint=str(b.checkpoint), env="pointmaze", maze=spec.maze, mass_scale=spec.mass_scale,
                             damping_scale=spec.damping_scale, episodes=n, seeds=(spec.seed,))
            return maze_problems(cfg.validate(), indices=[spec.index], image_size=model_image_size(b.model))[0]
        goal = sample_goals(b.goal_split, n, seed=spec.seed, offset=GOAL_OFFSET, shape=spec.shape)[spec.index]
        env = PushObjEnv(shape=goal.shape, shift=spec.shift, shift_level=spec.shift_level,
                         image_size=model_image_size(b.model), **b.physics)
        return Problem(seed=spec.seed, index=spec.index, goal=goal, env=env)

    @staticmethod
    def decoder_of(b: Bundle) -> Callable[[np.ndarray], np.ndarray] | None:
        """Latents (n, obs_dim) -> uint8 frames (n, S, S, 3) through the bundle's decoder (None without one)."""
        if b.decoder is None:
            return None

        def decode(z: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                x = b.decoder(torch.from_numpy(np.ascontiguousarray(z[..., :b.model.visual_dim])).float())
            return to_uint8_image(x).numpy()
        return decode

    def run(self, spec: RunSpec, stop: threading.Event, resume: threading.Event,
            on_begin: Callable[[EpisodeStream, Problem], None],
            on_step: Callable[[EpisodeStream], None]) -> EpisodeStream:
        """Run ``spec`` until every agent is done or ``stop`` is set; waits while ``resume`` is clear.

        ``on_begin(stream, problem)`` runs before the first MPC step, ``on_step(stream)`` after each one.
        """
        b = self.bundle(spec)
        problems = self.problems = {a: self.problem(spec) for a in spec.agents}
        adapters = {a: (Adapter(b.model, 1, spec.adapt) if a == ADAPTIVE else None) for a in spec.agents}
        first = next(iter(problems.values()))
        config = {**spec.to_dict(), "checkpoint": str(b.checkpoint),  # the objective the loop plans with
                  "mpc": asdict(spec.mpc().with_objective(first.env.planning_objective()))}
        stream = EpisodeStream(list(spec.agents), spec.max_steps, model=b.model, decode=self.decoder_of(b),
                               config=config, path_env=simulator(first))
        goal = first.goal
        for a in spec.agents:
            stream.begin(a, goal.start_state, goal.goal_state)
        on_begin(stream, first)
        gens = {a: run_episodes(b.model, [problems[a]], spec.mpc(), adapters[a], stop=stop) for a in spec.agents}
        active = list(spec.agents)
        try:
            while active and not stop.is_set():
                self._switch(self._take_shift(), {a: problems[a] for a in active}, stream)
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
            self._take_shift()  # a Shift now pressed as the run ended does not carry into the next one
        stream.stopped = stop.is_set() and any(not stream.done(a) for a in spec.agents)
        stream.finished = True
        return stream

    @staticmethod
    def _switch(pending: tuple[str | None, float | None] | None, problems: dict[str, Problem],
                stream: EpisodeStream) -> None:
        """A pending Shift now: each running agent's env switches before its next step's chunk."""
        if pending is None or not problems:
            return
        shift, level = pending
        steps = max(len(stream.tracks[a].steps) if a in stream.tracks else 0 for a in problems)
        switch = ShiftSwitch(at=steps + 1, shift=shift, level=level).check()
        for p in problems.values():
            p.switch = ShiftSwitch(switch.at, switch.shift, switch.level)
        stream.shift_switches.append({"at": switch.at, "shift": shift, "shift_level": switch.level})
