"""What one viewer run is: :class:`RunSpec` (validated control values) and the choices offered.

Environments are listed in ``ENVIRONMENTS`` (an :class:`EnvChoice` each: its variants and shifts);
PointMaze joins there once the library has it.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

from adajepa_mini.adaptation import PRESETS, AdaptConfig
from adajepa_mini.envs import SHAPES, SHIFTS, get_shape
from adajepa_mini.envs.shifts import check_shift
from adajepa_mini.evaluation import EvalConfig
from adajepa_mini.mpc import MPCConfig
from adajepa_mini.planning import CEMConfig, GDConfig

from .stream import ADAPTIVE, FROZEN

MODES = {"frozen": (FROZEN,), "adaptive": (ADAPTIVE,), "side by side": (FROZEN, ADAPTIVE)}
VIEWER_PRESETS = tuple(p for p in PRESETS if p not in ("frozen", "custom"))
FAST_CEM = CEMConfig(samples=64, topk=10, iterations=5)
FAST_GD = GDConfig(steps=30)
EVAL_EPISODES = EvalConfig(checkpoint=None).episodes
"""episodes per seed in the evaluation harness: (seed, index) names the same episode there"""
GOAL_OFFSET = EvalConfig(checkpoint=None).goal_offset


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
    shape: str = "T"
    shift: str | None = None
    shift_level: float | None = None
    planner: str = "cem"
    fast: bool = False
    mode: str = "side by side"
    adapt: AdaptConfig = field(default_factory=AdaptConfig)
    seed: int = 0
    index: int = 0
    max_steps: int = 20
    cem: CEMConfig | None = None
    """explicit CEM sizes (programmatic use; overrides ``fast``)"""
    gd: GDConfig | None = None
    """explicit GD settings (programmatic use; overrides ``fast``)"""

    def validate(self) -> "RunSpec":
        if self.env not in ENVIRONMENTS:
            raise ValueError(f"unknown environment {self.env!r}; valid: {', '.join(ENVIRONMENTS)}")
        get_shape(self.shape)
        self.shift_level = check_shift(self.shift, self.shift_level)
        if self.planner not in ("cem", "gd"):
            raise ValueError(f"unknown planner {self.planner!r}; valid planners: cem, gd")
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r}; valid modes: {', '.join(MODES)}")
        self.adapt.validate()
        for name, lo, hi in (("seed", 0, 2**31 - 1), ("index", 0, 10_000), ("max_steps", 1, 500)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
                raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {v!r}")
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


def parse_integer(value: Any, name: str) -> int:
    v = float(value)
    if not math.isfinite(v) or v != int(v):
        raise ValueError(f"{name} must be a whole number, got {value!r}")
    return int(v)


def parse_level(text: str) -> float | None:
    text = str(text).strip()
    if text.lower() in ("", "default"):
        return None
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"shift level must be a number or empty (the paper's level), got {text!r}") from None
