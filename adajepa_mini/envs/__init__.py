"""Environments: PushObj (pymunk) with shapes and shifts."""
from .pushobj import PushObjEnv, success, wrap_angle
from .shapes import SHAPES, TRAIN_SHAPES, UNSEEN_SHAPES, get_shape
from .shifts import SHIFTS

ENV_IDS = {"pushobj": "adajepa_mini/PushObj-v0"}


def register_envs() -> None:
    """Register the gymnasium ids (idempotent)."""
    import gymnasium as gym

    if ENV_IDS["pushobj"] not in gym.registry:
        gym.register(ENV_IDS["pushobj"], entry_point="adajepa_mini.envs.pushobj:PushObjEnv")


__all__ = ["PushObjEnv", "success", "wrap_angle", "SHAPES", "TRAIN_SHAPES", "UNSEEN_SHAPES",
           "get_shape", "SHIFTS", "ENV_IDS", "register_envs"]
