"""adajepa-mini."""
