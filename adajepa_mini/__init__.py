"""adajepa-mini: AdaJEPA (test-time adapted JEPA world models for MPC) on a laptop CPU."""
from .envs import register_envs

register_envs()

__version__ = "0.1.0"

from . import settings as _settings

_settings.set_threads()  # $ADAJEPA_THREADS or 1 (see settings.py); call settings.set_threads(n) to change
