"""adajepa-mini: AdaJEPA (test-time adapted JEPA world models for MPC) on a laptop CPU.

Importing the package registers its gymnasium ids and does nothing else; entry points (the CLI, the
viewer, the notebooks' ``notebook.setup()``, the benchmarks) set torch's thread count with
:func:`adajepa_mini.settings.set_threads`.
"""
from .envs import register_envs

register_envs()

__version__ = "0.1.0"
