"""Environments: PushObj (pymunk) with shapes and shifts; PointMaze (MuJoCo) with layouts and dynamics shifts.

The PointMaze names are imported on first use (importing MuJoCo takes about 0.4 s, which every CLI
command and PushObj user would otherwise pay).
"""
from typing import Any

from .goal_env import PLANNING_OBJECTIVES
from .layouts import MAZES, MEDIUM_MAZE, diverse_layouts
from .pushobj import (IMAGE_SIZE_RANGE, STATE_FIELDS, STATE_RANGES, PushObjEnv, check_action, check_state,
                      success, wrap_angle)
from .shapes import SHAPES, TRAIN_SHAPES, UNSEEN_SHAPES, get_shape
from .shifts import SHIFT_LEVEL_RANGES, SHIFTS
from .pushobj import (CONTACT_FRICTION_RANGE, INERTIA_MODELS, PHYSICS_DEFAULTS, UNRECORDED_PHYSICS,
                      check_physics, recorded_physics)

ENV_IDS = {"pushobj": "adajepa_mini/PushObj-v0", "pointmaze": "adajepa_mini/PointMaze-v0"}
_ENTRY_POINTS = {"pushobj": "adajepa_mini.envs.pushobj:PushObjEnv",
                 "pointmaze": "adajepa_mini.envs.pointmaze:PointMazeEnv"}


_POINTMAZE_NAMES = ("PointMazeEnv", "MASS_SCALE_RANGE", "DAMPING_SCALE_RANGE")


def __getattr__(name: str) -> Any:
    if name in _POINTMAZE_NAMES:
        from . import pointmaze
        return getattr(pointmaze, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def register_envs() -> None:
    """Register the gymnasium ids (idempotent)."""
    import gymnasium as gym

    for name, env_id in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=_ENTRY_POINTS[name])


__all__ = ["PushObjEnv", "success", "wrap_angle", "check_state", "check_action", "SHAPES", "TRAIN_SHAPES",
           "CONTACT_FRICTION_RANGE", "INERTIA_MODELS", "PHYSICS_DEFAULTS", "UNRECORDED_PHYSICS", "check_physics",
           "recorded_physics",
           "UNSEEN_SHAPES", "get_shape", "SHIFTS", "SHIFT_LEVEL_RANGES", "IMAGE_SIZE_RANGE", "STATE_FIELDS",
           "STATE_RANGES", "ENV_IDS", "register_envs", "PointMazeEnv", "MASS_SCALE_RANGE", "DAMPING_SCALE_RANGE",
           "MAZES", "MEDIUM_MAZE", "diverse_layouts", "PLANNING_OBJECTIVES"]
