"""Environments: PushObj (pymunk) with shapes and shifts."""
from .pushobj import (IMAGE_SIZE_RANGE, STATE_FIELDS, STATE_RANGES, PushObjEnv, check_action, check_state,
                      success, wrap_angle)
from .shapes import SHAPES, TRAIN_SHAPES, UNSEEN_SHAPES, get_shape
from .shifts import SHIFT_LEVEL_RANGES, SHIFTS

ENV_IDS = {"pushobj": "adajepa_mini/PushObj-v0"}


def register_envs() -> None:
    """Register the gymnasium ids (idempotent)."""
    import gymnasium as gym

    if ENV_IDS["pushobj"] not in gym.registry:
        gym.register(ENV_IDS["pushobj"], entry_point="adajepa_mini.envs.pushobj:PushObjEnv")


__all__ = ["PushObjEnv", "success", "wrap_angle", "check_state", "check_action", "SHAPES", "TRAIN_SHAPES",
           "UNSEEN_SHAPES", "get_shape", "SHIFTS", "SHIFT_LEVEL_RANGES", "IMAGE_SIZE_RANGE", "STATE_FIELDS",
           "STATE_RANGES", "ENV_IDS", "register_envs"]
