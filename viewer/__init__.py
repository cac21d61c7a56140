"""Live browser viewer (viser) for adajepa-mini episodes: ``python -m viewer`` or ``viewer.launch()``."""
from .app import RunSpec, ViewerApp, launch

__all__ = ["RunSpec", "ViewerApp", "launch"]
