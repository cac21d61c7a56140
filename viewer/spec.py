"""What one viewer run is: :class:`RunSpec` (validated control values), the choices offered and the
allowed range of every numeric control.

Defaults come from the library's config dataclasses (``MPCConfig``, ``EvalConfig``, ``AdaptConfig``);
ranges live in ``LIMITS`` / ``SHIFT_LEVELS`` and are read both by the GUI widgets and by the checks, so
a control's bounds are written once. Every check runs before any work starts and raises ValueError
naming the control, the value and what is allowed. Environments are listed in ``ENVIRONMENTS`` (an
:class:`EnvChoice` each: PushObj with its shapes and visual shifts, PointMaze with its mazes and the mass
and damping scales); :func:`RunSpec.default` is where each one's controls start.
"""
from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from adajepa_mini.adaptation import PRESETS, AdaptConfig
from adajepa_mini.envs import SHAPES, SHIFTS
from adajepa_mini.envs.layouts import EVAL_MAZES
from adajepa_mini.envs.pointmaze import DAMPING_SCALE_RANGE, MASS_SCALE_RANGE
from adajepa_mini.envs.shifts import COLOUR_SHIFTS, DEFAULT_LEVELS, SHIFT_LEVEL_RANGES, check_shift
from adajepa_mini.evaluation import EvalConfig, maze_setting
from adajepa_mini.mpc import MPCConfig
from adajepa_mini.planning import PLANNERS as PLANNER_KINDS
from adajepa_mini.planning import CEMConfig, GDConfig
from adajepa_mini.validation import check_number, check_unused, range_text

from .stream import ADAPTIVE, FROZEN

MODES = {"frozen": (FROZEN,), "adaptive": (ADAPTIVE,), "side by side": (FROZEN, ADAPTIVE)}
PLANNERS = tuple(PLANNER_KINDS)
VIEWER_PRESETS = tuple(p for p in PRESETS if p not in ("frozen", "custom"))
FAST_CEM = CEMConfig(samples=64, topk=10, iterations=5)
FAST_GD = GDConfig(steps=30)
_EVAL, _MPC = EvalConfig(checkpoint=None), MPCConfig()
"""the library's defaults, read (never restated) by RunSpec and the controls"""
EVAL_EPISODES = _EVAL.episodes
"""episodes per seed in the evaluation harness: (seed, index) names the same episode there"""
GOAL_OFFSET = _EVAL.goal_offset
NO_SHIFT = "none"
"""what the shift dropdown shows for no shift"""


def shown(value: Any, limit: int = 40) -> str:
    """``repr`` of a user-given value, cut to ``limit`` characters (a megabyte of text stays readable)."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


@dataclass(frozen=True)
class Range:
    """The allowed values of one numeric control: [lo, hi], integers only if ``integer``."""

    lo: float
    hi: float
    integer: bool = False

    def __str__(self) -> str:
        return f"{'an integer' if self.integer else 'a number'} in {range_text(self.lo, self.hi)}"

    def check(self, control: str, value: Any) -> float | int:
        """``value`` (a number, numeric text, or a whole float for an integer control: number widgets send
        floats) as a float / int inside the range, else ValueError naming the control, value and range."""
        v = value
        if isinstance(value, str):
            try:
                v = float(value.strip())
            except ValueError:
                v = None
        if self.integer and isinstance(v, float) and v.is_integer():
            v = int(v)
        try:
            return check_number(control, v, self.lo, self.hi, integer=self.integer)
        except ValueError:
            raise ValueError(f"{control} must be {self}, got {shown(value)}") from None


LIMITS = {
    "episode seed": Range(0, 2**31 - 1, integer=True),
    "episode index": Range(0, 999, integer=True),
    "max MPC steps": Range(1, 500, integer=True),
    "gradient steps": Range(0, 20, integer=True),
    "buffer size": Range(1, 100, integer=True),
    "lr scale (log10)": Range(-2.0, 1.0),
    "surprise gate": Range(0.0, 1.0),
    "mass scale": Range(*MASS_SCALE_RANGE),
    "damping scale": Range(*DAMPING_SCALE_RANGE),
}
"""every numeric control's range; each bounds the work of one MPC step or of one episode, so that Stop
(checked between MPC steps) always acts within seconds (the PointMaze scales are the library's
``MASS_SCALE_RANGE`` / ``DAMPING_SCALE_RANGE``)"""
MAZE_NUMBERS = ("mass scale", "damping scale")
"""the numeric controls of PointMaze only"""
SHIFT_LEVELS = {shift: Range(lo, hi) for shift, (lo, hi) in SHIFT_LEVEL_RANGES.items()}
"""the shift level's range per pixel shift (the library's ``SHIFT_LEVEL_RANGES``)"""
PLANNER_LIMITS = {"horizon": Range(1, 20, integer=True), "samples": Range(1, 2000, integer=True),
                  "topk": Range(1, 2000, integer=True), "iterations": Range(1, 100, integer=True),
                  "steps": Range(1, 1000, integer=True)}
"""bounds of the explicit CEM / GD sizes a program may pass in a RunSpec (no GUI control)"""


def check_choice(control: str, value: Any, choices: tuple[str, ...] | list[str]) -> str:
    """``value`` if it is one of ``choices``, else ValueError listing them."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{control} must be one of {', '.join(choices)}; got {shown(value)}")
    return value


def check_level(shift: str | None, level: Any) -> float | None:
    """A shift level (number or numeric text; None = the paper's level) inside the shift's range."""
    if level is None:
        return None
    if shift is None or shift in COLOUR_SHIFTS:
        raise ValueError(f"shift level {shown(level)} has no effect with visual shift {shift or NO_SHIFT!r}: "
                         f"clear it, or pick one of the pixel shifts {', '.join(SHIFT_LEVELS)}")
    try:
        return float(SHIFT_LEVELS[shift].check(f"shift level for {shift}", level))
    except ValueError as e:
        raise ValueError(f"{e} (empty: the paper's level {DEFAULT_LEVELS[shift]:g})") from None


def parse_level(text: Any, shift: str | None) -> float | None:
    """The shift level control: empty = the paper's level (None), else a number in the shift's range."""
    text = str(text).strip()
    return None if text.lower() in ("", "default") else check_level(shift, text)


def parse_buffer(text: Any) -> tuple[str, int]:
    """The buffer control: ``recentN``, ``hardN`` (N transitions; no N: the default size) or ``none``
    -> (kind, size)."""
    raw = str(text).strip().lower()
    m = re.fullmatch(r"(recent|hard)(\d{1,6})?|none", raw)
    rng, default = LIMITS["buffer size"], AdaptConfig().buffer_size
    if m is None or (m.group(2) is not None and not rng.lo <= int(m.group(2)) <= rng.hi):
        raise ValueError(f"buffer must be recentN or hardN with N {rng}, or none; got {shown(text)}")
    if raw == "none":
        return "none", default
    return m.group(1), int(m.group(2)) if m.group(2) is not None else default


def buffer_text(cfg: AdaptConfig) -> str:
    """How the buffer control shows an AdaptConfig's buffer (``recent5``, ``hard3``, ``none``)."""
    return "none" if cfg.buffer == "none" else f"{cfg.buffer}{cfg.buffer_size}"


@dataclass(frozen=True)
class EnvChoice:
    """An environment family the viewer offers: its library key (``evaluate --env``), block shapes and
    visual shifts (PushObj; PointMaze has neither: its mazes depend on the checkpoint, see
    :data:`PLAYABLE_MAZES`, and its shifts are the mass and damping scales)."""

    key: str
    variants: tuple[str, ...]
    shifts: tuple[str, ...]


ENVIRONMENTS = {"PushObj": EnvChoice("pushobj", tuple(SHAPES), SHIFTS), "PointMaze": EnvChoice("pointmaze", (), ())}
ENV_LABELS = {c.key: label for label, c in ENVIRONMENTS.items()}
"""the dropdown label of each library env key (``pushobj`` -> ``PushObj``)"""
PLAYABLE_MAZES = {"medium": ("medium",), "diverse": ("heldout",)}
"""the evaluation mazes (``layouts.EVAL_MAZES``) a PointMaze model plays, by the ``maze`` of the data it was
trained on: a medium-maze model the medium maze, a diverse-layouts model the 5 held-out layouts (the
paper's unseen-layout test); a checkpoint that names neither plays both"""
MAZE_SHOWCASE = {"medium": {"damping_scale": 50.0, "planner": "gd", "seed": 100, "index": 14}}
"""where the PointMaze controls start, per maze, beyond the library's defaults: the medium maze under
damping 50 with GD, tuning seed 100, episode 14, where adaptation changes the outcome. With the library's
defaults (the medium maze's objective, the default adaptation) frozen solves 5 of that seed's first 20
episodes and adapted 9 (results/pointmaze_tuning2/all0_damping50_gate0.md); in episode 14 the frozen ball
misses the goal in 20 MPC steps and the adapted one reaches it at step 14 (eval norm; with the default train-mode
statistics since issue 38: step 13, and frozen 4 vs adapted 7 of the first 15 episodes: `compare --checkpoint
adajepa_mini/checkpoints/pointmaze.pt --env pointmaze --maze medium --damping-scale 50 --planner gd --episodes 15
--seeds 100 --batch 15 --presets predlast+enclast`)"""

PUSHOBJ_SHOWCASE = {"shift": "dark", "planner": "gd", "seed": 100, "index": 5}
"""where the PushObj controls start beyond the library's defaults: the shipped PushT model under the dark shift
with GD, tuning seed 100, episode 5. With the library's defaults (the paper's loop with train-mode
normalisation statistics) frozen solves 4 of that seed's 50 episodes and adapted 14
(results/norm/tune/dark_ref_init.json); in episode 5 the frozen agent ends 261 px from the goal and the
adapted one reaches it at step 7 (seeds 0-2: frozen 2.7%, adapted 40.7%, results/norm/)"""


class BusyError(RuntimeError):
    """Run was pressed while an episode is running."""


@dataclass
class RunSpec:
    """Everything one viewer run needs (built from the controls and validated before it is queued)."""

    env: str = "PushObj"
    shape: str = _EVAL.shape
    shift: str | None = None
    shift_level: float | None = None
    maze: str = _EVAL.maze
    """PointMaze: the evaluation maze (``medium`` or ``heldout``; which ones a checkpoint plays: PLAYABLE_MAZES)"""
    mass_scale: float = _EVAL.mass_scale
    """PointMaze: the ball's mass scale"""
    damping_scale: float = _EVAL.damping_scale
    """PointMaze: the joint damping scale"""
    planner: str = _MPC.planner
    fast: bool = False
    mode: str = "side by side"
    adapt: AdaptConfig = field(default_factory=AdaptConfig)
    seed: int = _EVAL.seeds[0]
    index: int = 0
    max_steps: int = _MPC.max_steps
    cem: CEMConfig | None = None
    """explicit CEM sizes (programmatic use; overrides ``fast``)"""
    gd: GDConfig | None = None
    """explicit GD settings (programmatic use; overrides ``fast``)"""

    @classmethod
    def default(cls, env: str = "PushObj", maze: str | None = None) -> "RunSpec":
        """Where the controls of ``env`` start: the library's defaults with :data:`PUSHOBJ_SHOWCASE`, and for
        PointMaze ``maze`` (default: the library's) with its :data:`MAZE_SHOWCASE` setting."""
        check_choice("environment", env, tuple(ENVIRONMENTS))
        if ENVIRONMENTS[env].key != "pointmaze":
            return cls(env=env, **PUSHOBJ_SHOWCASE)
        maze = _EVAL.maze if maze is None else check_choice("maze", maze, EVAL_MAZES)
        return cls(env=env, maze=maze, **MAZE_SHOWCASE.get(maze, {}))

    @property
    def env_key(self) -> str:
        """The library's name of the environment family (``pushobj`` or ``pointmaze``)."""
        return ENVIRONMENTS[self.env].key

    def setting(self) -> str:
        """What the episode faces: ``T / blur`` or ``PointMaze medium / damping 50``."""
        if self.env_key == "pointmaze":
            return maze_setting(asdict(self))
        return f"{self.shape}{' / ' + self.shift if self.shift else ''}"

    def validate(self) -> "RunSpec":
        """Check every field (ValueError naming the control, the value and what is allowed); returns self."""
        check_choice("environment", self.env, tuple(ENVIRONMENTS))
        if self.env_key == "pointmaze":
            check_unused(self, ["shape", "shift", "shift_level"], "with environment PointMaze (its shifts are the "
                         "mass and damping scales)")
            check_choice("maze", self.maze, EVAL_MAZES)
            self.mass_scale = float(LIMITS["mass scale"].check("mass scale (mass_scale)", self.mass_scale))
            self.damping_scale = float(LIMITS["damping scale"].check("damping scale (damping_scale)",
                                                                     self.damping_scale))
        else:
            check_unused(self, ["maze", "mass_scale", "damping_scale"], f"with environment {self.env} (they are "
                         "PointMaze's)")
            check_choice("shape", self.shape, ENVIRONMENTS[self.env].variants)
            if self.shift is not None:
                check_choice("visual shift", self.shift, ENVIRONMENTS[self.env].shifts)
            self.shift_level = check_shift(self.shift, check_level(self.shift, self.shift_level))
        check_choice("planner", self.planner, PLANNERS)
        check_choice("mode", self.mode, tuple(MODES))
        if not isinstance(self.fast, bool):
            raise ValueError(f"fast planning must be True or False, got {shown(self.fast)}")
        for label, name in (("episode seed", "seed"), ("episode index", "index"), ("max MPC steps", "max_steps")):
            _check_int(f"{label} ({name})", getattr(self, name), LIMITS[label])
        a = self.adapt
        if not isinstance(a, AdaptConfig):
            raise ValueError(f"adapt must be an AdaptConfig, got {shown(a)}")
        _check_int("gradient steps (adapt.steps)", a.steps, LIMITS["gradient steps"])
        _check_int("buffer size (adapt.buffer_size)", a.buffer_size, LIMITS["buffer size"])
        log_lr = LIMITS["lr scale (log10)"]
        Range(10 ** log_lr.lo, 10 ** log_lr.hi).check("lr scale (adapt.lr_scale)", a.lr_scale)
        LIMITS["surprise gate"].check("surprise gate (adapt.gate)", a.gate)
        a.validate()
        for name, cfg, kind in (("cem", self.cem, CEMConfig), ("gd", self.gd, GDConfig)):
            if cfg is None:
                continue
            if not isinstance(cfg, kind):
                raise ValueError(f"{name} must be a {kind.__name__} or None, got {shown(cfg)}")
            for f in fields(cfg):
                if f.name in PLANNER_LIMITS:  # the viewer's tighter caps (Stop acts between MPC steps)
                    _check_int(f"{name}.{f.name}", getattr(cfg, f.name), PLANNER_LIMITS[f.name])
        MPCConfig(cem=self.cem or CEMConfig(), gd=self.gd or GDConfig()).validate()  # the library's checks
        return self

    @property
    def agents(self) -> tuple[str, ...]:
        return MODES[self.mode]

    def mpc(self) -> MPCConfig:
        cfg = MPCConfig(planner=self.planner, max_steps=self.max_steps)
        if self.fast:
            cfg.cem, cfg.gd = CEMConfig(**asdict(FAST_CEM)), GDConfig(**asdict(FAST_GD))
        cfg.cem, cfg.gd = self.cem or cfg.cem, self.gd or cfg.gd
        return cfg

    def to_dict(self) -> dict:
        d = asdict(self)
        d["adapt"] = self.adapt.to_dict()
        d.pop("cem"), d.pop("gd")
        d["mpc"] = asdict(self.mpc())
        return d


def _check_int(control: str, value: Any, rng: Range) -> int:
    """An int field of a RunSpec (a bool, float or text is refused: programs pass ints)."""
    try:
        return int(check_number(control, value, rng.lo, rng.hi, integer=True))
    except ValueError:
        raise ValueError(f"{control} must be {rng}, got {shown(value)}") from None
