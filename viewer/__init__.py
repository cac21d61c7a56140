"""Live browser viewer (viser) for adajepa-mini episodes: ``python -m viewer`` or ``viewer.launch()``."""
from .app import ViewerApp, launch
from .spec import RunSpec

__all__ = ["RunSpec", "ViewerApp", "launch"]
