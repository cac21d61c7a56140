"""The viewer's GUI controls: :class:`RunControls` (what to run, read into a validated RunSpec, and the
Run / Pause / Stop / Reset buttons) and :class:`ViewControls` (replay, export and display options).

Initial values come from ``RunSpec.default(env)`` and ``AdaptConfig()`` (themselves the library's
defaults, plus the PointMaze showcase setting) and each number widget's bounds from ``spec.LIMITS``: no
knob is restated here. Choosing an environment shows its controls (PushObj: shape, visual shift and
level; PointMaze: maze, mass and damping scale) and sets planner, seed, index and the PointMaze knobs to
where that environment starts. Values arriving from a tab are never trusted: :meth:`RunControls.read`
checks every one on the server (a hostile client can send NaN, 1e9 or a megabyte of text whatever the
widget's bounds) and names the control, the value and the allowed range.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import viser

from adajepa_mini.adaptation import AdaptConfig

from .spec import (ENVIRONMENTS, FAST_CEM, FAST_GD, LIMITS, MAZE_NUMBERS, MODES, NO_SHIFT, PLANNERS, SHIFT_LEVELS,
                   VIEWER_PRESETS, Range, RunSpec, buffer_text, check_choice, parse_buffer, parse_level)


def _level_hint() -> str:
    ranges = ", ".join(f"{s} {r.lo:g}..{r.hi:g}" for s, r in SHIFT_LEVELS.items())
    return f"empty: the paper's level for the shift ({ranges})"


class RunControls:
    """The "Episode" and "Planner and adaptation" folders and the run buttons.

    ``mazes``: the environments offered (dropdown labels, in order) with the mazes each one's model plays
    (() for PushObj); ``env``: the one selected first.
    """

    def __init__(self, gui: Any, mazes: dict[str, tuple[str, ...]], env: str):
        self.gui, self.mazes = gui, dict(mazes)
        spec, adapt = RunSpec(), AdaptConfig()
        pushobj = ENVIRONMENTS[spec.env]
        maze = RunSpec.default("PointMaze")
        maze_options = next((m for m in self.mazes.values() if m), (maze.maze,))
        with gui.add_folder("Episode"):
            self.env_in = gui.add_dropdown("environment", tuple(self.mazes), initial_value=env)
            self.shape_in = gui.add_dropdown("shape", pushobj.variants, initial_value=spec.shape)
            self.shift_in = gui.add_dropdown("visual shift", (NO_SHIFT, *pushobj.shifts),
                                             initial_value=spec.shift or NO_SHIFT)
            self.level_in = gui.add_text("shift level", "", hint=_level_hint())
            self.shift_now_button = gui.add_button(
                "Shift now", icon=viser.Icon.BOLT,
                hint="switch the running episode's camera to the visual shift and level above (none: clean) from "
                     "its next MPC step on, goal image included: the model loses the scene; watch it regain it")
            self.maze_in = gui.add_dropdown("maze", maze_options, initial_value=maze_options[0],
                                            hint="the goal set: medium (the medium maze) or heldout (the 5 "
                                                 "held-out 8x8 layouts); the ones this model plays")
            self.mass_in = self._number("mass scale", maze.mass_scale, step=0.1,
                                        hint="ball mass x this (0.2: the paper's low mass)")
            self.damping_in = self._number("damping scale", maze.damping_scale, step=1,
                                           hint="joint damping x this (20: the paper's high damping)")
            self.seed_in = self._number("episode seed", spec.seed)
            self.index_in = self._number("episode index", spec.index)
            self.steps_in = self._number("max MPC steps", spec.max_steps)
        with gui.add_folder("Planner and adaptation"):
            self.planner_in = gui.add_dropdown("planner", PLANNERS, initial_value=spec.planner)
            self.fast_in = gui.add_checkbox("fast planning", spec.fast,
                                            hint=f"CEM {FAST_CEM.samples} samples x {FAST_CEM.iterations} "
                                                 f"iterations, GD {FAST_GD.steps} steps (default: standard sizes)")
            self.mode_in = gui.add_dropdown("mode", tuple(MODES), initial_value=spec.mode)
            self.preset_in = gui.add_dropdown("adaptation preset", VIEWER_PRESETS, initial_value=adapt.preset)
            lr = LIMITS["lr scale (log10)"]
            self.lr_in = gui.add_slider("lr scale (log10)", lr.lo, lr.hi, 0.1, math.log10(adapt.lr_scale),
                                        marks=tuple((v, f"{10 ** v:g}x") for v in range(int(lr.lo), int(lr.hi) + 1)))
            self.grad_in = self._number("gradient steps", adapt.steps)
            rng = LIMITS["buffer size"]
            self.buffer_in = gui.add_text("buffer", buffer_text(adapt),
                                          hint=f"recentN, hardN (N {rng.lo:g}..{rng.hi:g}) or none")
            self.gate_in = self._number("surprise gate", adapt.gate, step=0.01,
                                        hint="update only when the buffer's prediction loss exceeds this "
                                             "(0: every step, as in the paper)")
        self.run_button = gui.add_button("Run", color="green", icon=viser.Icon.PLAYER_PLAY)
        self.pause_button = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
        self.stop_button = gui.add_button("Stop", color="red", icon=viser.Icon.PLAYER_STOP)
        self.reset_button = gui.add_button("Reset", icon=viser.Icon.REFRESH)
        self.numbers = {"episode seed": self.seed_in, "episode index": self.index_in, "max MPC steps": self.steps_in,
                        "lr scale (log10)": self.lr_in, "gradient steps": self.grad_in, "surprise gate": self.gate_in,
                        "mass scale": self.mass_in, "damping scale": self.damping_in}
        """every numeric control by its label (= its key in spec.LIMITS)"""
        self.shift_in.on_update(lambda _: setattr(self.level_in, "value", ""))  # a level belongs to its shift
        self.env_changed()

    def _number(self, label: str, initial: float, step: float = 1, hint: str | None = None) -> Any:
        """A number widget bounded by LIMITS[label]; float-typed, so that a fractional or NaN value a tab
        sends reaches :meth:`read` as sent (viser casts updates to the initial value's type)."""
        rng = LIMITS[label]
        return self.gui.add_number(label, float(initial), min=rng.lo, max=rng.hi, step=step, hint=hint)

    @property
    def env_key(self) -> str:
        """The library name of the selected environment family (ValueError for a value outside the options)."""
        return ENVIRONMENTS[check_choice("environment", self.env_in.value, tuple(self.env_in.options))].key

    def env_changed(self) -> None:
        """Show the chosen environment's controls and offer its shapes and shifts or mazes; then
        :meth:`maze_changed` (PointMaze) or PushObj's defaults for planner, seed and index."""
        env = self.env_in.value
        maze = self.env_key == "pointmaze"
        for h in (self.shape_in, self.shift_in, self.level_in, self.shift_now_button):
            h.visible = not maze
        for h in (self.maze_in, self.mass_in, self.damping_in):
            h.visible = maze
        if maze:
            self.maze_in.options = self.mazes[env]
            self.maze_in.value = self.maze_in.options[0]
            self.maze_changed()
        else:
            choice = ENVIRONMENTS[env]
            self.shape_in.options = choice.variants
            self.shift_in.options = (NO_SHIFT, *choice.shifts)
            self._start_at(RunSpec.default(env))

    def maze_changed(self) -> None:
        """Planner, seed, index, mass and damping scale to where the chosen maze starts."""
        maze = check_choice("maze", self.maze_in.value, tuple(self.maze_in.options))
        self._start_at(RunSpec.default(self.env_in.value, maze))

    def _start_at(self, spec: RunSpec) -> None:
        self.planner_in.value = spec.planner
        if spec.env_key != "pointmaze":
            self.shift_in.value = spec.shift or NO_SHIFT
        for h, v in ((self.seed_in, spec.seed), (self.index_in, spec.index), (self.mass_in, spec.mass_scale),
                     (self.damping_in, spec.damping_scale)):
            h.value = float(v)

    def read_shift(self) -> tuple[str | None, float | None]:
        """The visual shift and level controls as (shift, level), checked (for Shift now)."""
        pick = check_choice(self.shift_in.label, self.shift_in.value, tuple(self.shift_in.options))
        shift = None if pick == NO_SHIFT else pick
        return shift, parse_level(self.level_in.value, shift)

    def read(self) -> RunSpec:
        """The controls as a validated RunSpec (ValueError naming the control, the value and the range): the
        chosen environment's own controls and the shared ones."""
        maze = self.env_key == "pointmaze"
        own = (self.maze_in,) if maze else (self.shape_in, self.shift_in)
        pick = {h.label: check_choice(h.label, h.value, tuple(h.options)) for h in
                (self.env_in, *own, self.planner_in, self.mode_in, self.preset_in)}
        num = {label: LIMITS[label].check(label, h.value) for label, h in self.numbers.items()
               if maze or label not in MAZE_NUMBERS}
        kind, size = parse_buffer(self.buffer_in.value)
        adapt = AdaptConfig(preset=pick["adaptation preset"], steps=num["gradient steps"],
                            lr_scale=float(10 ** num["lr scale (log10)"]), buffer=kind, buffer_size=size,
                            gate=num["surprise gate"])
        if maze:
            own_fields = dict(maze=pick["maze"], mass_scale=num["mass scale"], damping_scale=num["damping scale"])
        else:
            shift = None if pick["visual shift"] == NO_SHIFT else pick["visual shift"]
            own_fields = dict(shape=pick["shape"], shift=shift, shift_level=parse_level(self.level_in.value, shift))
        return RunSpec(env=pick["environment"], planner=pick["planner"], fast=bool(self.fast_in.value),
                       mode=pick["mode"], adapt=adapt, seed=num["episode seed"], index=num["episode index"],
                       max_steps=num["max MPC steps"], **own_fields).validate()


class ViewControls:
    """The "Replay, export, display" folder."""

    def __init__(self, gui: Any, export_dir: Path):
        with gui.add_folder("Replay, export, display"):
            self.replay_in = gui.add_slider("replay step", 0, 1, 1, 0, disabled=True)
            self.export_button = gui.add_button("Export GIF + JSON", disabled=True, icon=viser.Icon.DOWNLOAD)
            self.export_md = gui.add_markdown(f"exports go to `{export_dir}`")
            self.light_in = gui.add_checkbox("nicer 3D lighting", False,
                                             hint="environment map and shadows: costs CPU in a browser without a GPU")
            self.live3d_in = gui.add_checkbox("live 3D scene", True,
                                              hint="off: the 3D scene is drawn when the episode ends (a browser "
                                                   "without a GPU re-renders it on every step, on the same CPU)")

    def enable_replay(self, n_steps: int | None) -> None:
        """Replay and export for a finished run of ``n_steps`` MPC steps (None: disable both)."""
        if n_steps is not None:
            self.replay_in.max = max(1, n_steps)
            self.replay_in.value = n_steps
        self.replay_in.disabled = self.export_button.disabled = n_steps is None

    def replay_step(self, n_steps: int) -> int:
        """The replay slider's step, checked against the finished run's ``n_steps``."""
        return int(Range(0, n_steps, integer=True).check("replay step", self.replay_in.value))
