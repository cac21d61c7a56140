"""adajepa-mini: AdaJEPA (test-time adapted JEPA world models for MPC) on a laptop CPU."""
from .envs import register_envs

register_envs()

__version__ = "0.1.0"
