"""The two uPlot panels of a run (latent prediction error, cumulative success), updated every MPC step.

Why a panel never holds empty data: viser 1.1.1's uPlot component (``UplotComponent.tsx``) keeps the
x range *relative* to the data's x extent across updates (``relMin`` / ``relMax``, so a user's zoom
survives new data). For an empty data tuple that extent is (+inf, -inf): its span, -inf, slips past the
component's ``span === 0`` guard, the stored relative range becomes NaN, the chart's x scale is NaN for
good, and every later ``.data`` draws no series (axes and legend only). So before the first MPC step
(and when the replay slider is at 0) a panel shows one placeholder point, x = 1 with NaN values: it
draws nothing, keeps the extent finite, and the chart then follows the data as it grows.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from .stream import HEX

SUCCESS_RANGE = (-0.05, 1.05)
"""y range of the cumulative-success plot (0 and 1 lines are drawn whole, not on the frame's edge)"""


def plot_data(series: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """uPlot data for viser: float64 arrays, one placeholder point (x = 1, NaN values) if empty."""
    if len(series[0]) == 0:
        return (np.ones(1), *(np.full(1, np.nan) for _ in series[1:]))
    return tuple(np.asarray(s, dtype=np.float64) for s in series)


class PlotPanel:
    """The error and success plots for a set of agents (one line each, in the agent's colour)."""

    ERROR_TITLE = "latent prediction error (executed chunk)"
    SUCCESS_TITLE = "cumulative success"

    def __init__(self, gui: Any, folder: Any):
        self.gui, self.folder = gui, folder
        self.error: Any = None
        self.success: Any = None

    def reset(self, agents: tuple[str, ...]) -> None:
        """New (empty) plots with one series per agent."""
        for h in (self.error, self.success):
            if h is not None:
                h.remove()
        empty = plot_data(tuple(np.zeros(0) for _ in range(len(agents) + 1)))
        series = ({"label": "MPC step"},
                  *({"label": a, "stroke": HEX[a], "width": 2, "points": {"show": True, "size": 5}} for a in agents))
        with self.folder:
            self.error = self.gui.add_uplot(empty, series, title=self.ERROR_TITLE, scales={"x": {"time": False}},
                                            aspect=1.6, order=1.0)
            self.success = self.gui.add_uplot(empty, series, title=self.SUCCESS_TITLE, aspect=2.2, order=2.0,
                                              scales={"x": {"time": False}, "y": {"range": SUCCESS_RANGE}})

    def show(self, error: tuple[np.ndarray, ...], success: tuple[np.ndarray, ...]) -> None:
        """Send both plots' data (x, one y per agent) to every tab."""
        self.error.data = plot_data(error)
        self.success.data = plot_data(success)
