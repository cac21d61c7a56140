"""What one viewer run is: :class:`RunSpec` (validated control values), the choices offered and the
allowed range of every numeric control.

Defaults come from the library's config dataclasses (``MPCConfig``, ``EvalConfig``, ``AdaptConfig``);
ranges live in ``LIMITS`` / ``SHIFT_LEVELS`` and are read both by the GUI widgets and by the checks, so
a control's bounds are written once. Every check runs before any work starts and raises ValueError
naming the control, the value and what is allowed. Environments are listed in ``ENVIRONMENTS`` (an
:class:`EnvChoice` each: its variants and shifts); PointMaze joins there once the library has it.
"""
from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from adajepa_mini.adaptation import PRESETS, AdaptConfig
from adajepa_mini.envs import SHAPES, SHIFTS
from adajepa_mini.envs.shifts import COLOUR_SHIFTS, DEFAULT_LEVELS, SHIFT_LEVEL_RANGES, check_shift
from adajepa_mini.evaluation import EvalConfig
from adajepa_mini.mpc import MPCConfig
from adajepa_mini.planning import PLANNERS as PLANNER_KINDS
from adajepa_mini.planning import CEMConfig, GDConfig
from adajepa_mini.validation import check_number, range_text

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
}
"""every numeric control's range; each bounds the work of one MPC step or of one episode, so that Stop
(checked between MPC steps) always acts within seconds"""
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
    """An environment family the viewer offers: its variants and shifts (PointMaze joins here)."""

    key: str
    variants: tuple[str, ...]
    shifts: tuple[str, ...]


ENVIRONMENTS = {"PushObj": EnvChoice("pushobj", tuple(SHAPES), SHIFTS)}


class BusyError(RuntimeError):
    """Run was pressed while an episode is running."""


@dataclass
class RunSpec:
    """Everything one viewer run needs (built from the controls and validated before it is queued)."""

    env: str = "PushObj"
    shape: str = _EVAL.shape
    shift: str | None = None
    shift_level: float | None = None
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

    def validate(self) -> "RunSpec":
        """Check every field (ValueError naming the control, the value and what is allowed); returns self."""
        check_choice("environment", self.env, tuple(ENVIRONMENTS))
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
