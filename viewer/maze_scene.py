"""3D drawing of a PointMaze layout in viser: the floor, one box per wall cell, start and goal markers,
and each agent's ball with its executed and planned paths.

The maze is drawn on the PushObj board's square (``scene.BOARD_SIDE`` units wide, one camera frames both):
an H x W layout gets ``BOARD_SIDE / max(H, W)`` scene units per cell, centred on the square. Maze
coordinates (cell centres as ``adajepa_mini.envs.layouts.cell_to_xy``: x right, y up) keep their
directions, so seen from above (+z) the maze looks like the observation image. Sizes are the env's
(wall height, the drawn ball radius, the success distance), and so is the wall colour; the floor is the
PushObj board's light grey, on which the blue and red paths show (the env's dark blue floor hides the blue).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from adajepa_mini.envs.layouts import Layout, cell_to_xy
from adajepa_mini.envs.pointmaze import BALL_DRAW_RADIUS, SUCCESS_DISTANCE, WALL_COLOUR, WALL_HEIGHT

from .scene import BOARD_COLOUR, BOARD_SIDE, GOAL_COLOUR, Layer, Lines, shade

START_COLOUR = (90, 90, 90)


def cell_units(layout: Layout) -> float:
    """Scene units per maze cell (the layout fills the board's square)."""
    return BOARD_SIDE / max(len(layout), len(layout[0]))


def maze_to_scene(layout: Layout, xy: np.ndarray, z: float = 0.0) -> np.ndarray:
    """Maze coordinates (..., 2) -> scene points (..., 3) at height ``z`` (scene units)."""
    xy = np.asarray(xy, dtype=np.float64)
    out = np.empty(xy.shape[:-1] + (3,))
    out[..., :2] = BOARD_SIDE / 2 + xy[..., :2] * cell_units(layout)
    out[..., 2] = z
    return out


def wall_boxes(layout: Layout) -> list[tuple[tuple[int, int], np.ndarray, np.ndarray]]:
    """Each wall cell as ((row, col), scene centre (3,), scene dimensions (3,))."""
    s = cell_units(layout)
    h = WALL_HEIGHT * s
    return [((r, c), maze_to_scene(layout, cell_to_xy(layout, r, c), h / 2), np.array([s, s, h]))
            for r, row in enumerate(layout) for c, v in enumerate(row) if v]


class MazeBoard(Layer):
    """The maze: floor and walls of the current layout, the start (a grey disc) and the goal (the
    translucent green disc of success distance around it)."""

    def __init__(self, scene: Any, root: str = "/maze"):
        super().__init__(scene, root)
        self.layout: Layout | None = None
        self.walls: list[Any] = []
        self.markers: list[Any] = []

    def set_layout(self, layout: Layout) -> None:
        """Draw ``layout``'s floor and walls (nothing to do if it is already drawn)."""
        if layout == self.layout:
            return
        self.clear_markers()
        for h in self.walls:
            h.remove()
        self.layout = layout
        h, w = len(layout), len(layout[0])
        s = cell_units(layout)
        self.walls = [self.scene.add_box(f"{self.root}/floor", color=BOARD_COLOUR, dimensions=(w * s, h * s, 0.02),
                                         position=(BOARD_SIDE / 2, BOARD_SIDE / 2, -0.011), cast_shadow=False)]
        self.walls += [self.scene.add_box(f"{self.root}/walls/r{r}c{c}", color=WALL_COLOUR, dimensions=tuple(dims),
                                          position=tuple(centre)) for (r, c), centre, dims in wall_boxes(layout)]

    @property
    def n_walls(self) -> int:
        """Wall boxes drawn (the floor not counted)."""
        return max(len(self.walls) - 1, 0)

    def set_markers(self, start_state: np.ndarray, goal_state: np.ndarray) -> None:
        """The start and the goal of an episode on the drawn layout (replaces the previous ones)."""
        self.clear_markers()
        s = cell_units(self.layout)
        self.markers = [
            self.scene.add_cylinder(f"{self.root}/goal", radius=SUCCESS_DISTANCE * s, height=0.02, color=GOAL_COLOUR,
                                    opacity=0.45, position=tuple(maze_to_scene(self.layout, goal_state[:2], 0.012)),
                                    cast_shadow=False),
            self.scene.add_cylinder(f"{self.root}/start", radius=BALL_DRAW_RADIUS * s, height=0.015, color=START_COLOUR,
                                    position=tuple(maze_to_scene(self.layout, start_state[:2], 0.008)),
                                    cast_shadow=False)]

    def clear_markers(self) -> None:
        for h in self.markers:
            h.remove()
        self.markers = []


class BallDrawing(Lines):
    """One agent's ball, its executed path and its planned path, in the agent's colour (the planned path
    lighter and higher)."""

    def __init__(self, scene: Any, name: str, colour: tuple[int, int, int], layout: Layout):
        super().__init__(scene, f"/agents/{name}")
        self.colour, self.layout = colour, layout
        self.radius = BALL_DRAW_RADIUS * cell_units(layout)
        self.ball = scene.add_icosphere(f"{self.root}/ball", radius=self.radius, color=colour, subdivisions=2)

    def set_state(self, state: np.ndarray) -> None:
        """Move the ball to a 4-D state (x, y, vx, vy)."""
        self.ball.position = tuple(maze_to_scene(self.layout, state[:2], self.radius))

    def set_track(self, track: Any, n: int) -> None:
        """Draw an :class:`~viewer.stream.AgentTrack` as of its step ``n`` (0: the start)."""
        self.set_state(track.states(n)[-1])
        self.set_line("agent_path", maze_to_scene(self.layout, track.agent_xy(n), 0.03), self.colour, 0.035)
        planned = track.steps[n - 1].planned_xy if n else None
        self.set_line("planned_path", None if planned is None else maze_to_scene(self.layout, planned, 0.06),
                      shade(self.colour, 1.4), 0.02)

    def remove(self) -> None:
        self.ball.remove()
        self.remove_lines()
