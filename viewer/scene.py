"""3D drawing of the PushObj board in viser (pure geometry helpers + handles that stream poses; the
PointMaze scene is :mod:`viewer.maze_scene`).

World pixels map to scene units with ``SCALE`` px per unit; the image's y axis points down, the
scene's up, so a world point (x, y) is drawn at (x / SCALE, (512 - y) / SCALE, z) and a block angle
``a`` (measured in image coordinates) becomes a turn of ``-a`` about +z. Seen from above (+z), the
board therefore looks like the observation image.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from adajepa_mini.envs.pushobj import AGENT_RADIUS, ANCHOR_COLOUR, WORLD

SCALE = 100.0
"""world pixels per scene unit (the 512 px board is 5.12 units wide)"""
BLOCK_HEIGHT = 0.25
AGENT_HEIGHT = 0.35
GOAL_COLOUR = (40, 180, 70)
BOARD_COLOUR = (236, 236, 236)


def to_scene(xy: np.ndarray, z: float = 0.0) -> np.ndarray:
    """World pixel coordinates (..., 2) -> scene points (..., 3) at height ``z``."""
    xy = np.asarray(xy, dtype=np.float64)
    out = np.empty(xy.shape[:-1] + (3,))
    out[..., 0] = xy[..., 0] / SCALE
    out[..., 1] = (WORLD - xy[..., 1]) / SCALE
    out[..., 2] = z
    return out


def yaw_wxyz(angle: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a world (image-coordinate) angle, as a turn about scene +z."""
    return np.array([math.cos(-angle / 2), 0.0, 0.0, math.sin(-angle / 2)])


def block_parts(boxes: tuple, pose: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each box (x0, y0, x1, y1) of a shape at pose (x, y, angle): (scene centre, scene dimensions).

    Uses the env's rendering transform (a local point p goes to R(angle) p + (x, y) in world pixels).
    """
    x, y, a = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(a), math.sin(a)
    parts = []
    for x0, y0, x1, y1 in boxes:
        lx, ly = (x0 + x1) / 2, (y0 + y1) / 2
        centre = to_scene(np.array([x + c * lx - s * ly, y + s * lx + c * ly]), BLOCK_HEIGHT / 2)
        parts.append((centre, np.array([(x1 - x0) / SCALE, (y1 - y0) / SCALE, BLOCK_HEIGHT])))
    return parts


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """Polyline points (N, 3) -> line segments (N-1, 2, 3) for ``add_line_segments``."""
    points = np.asarray(points, dtype=np.float32)
    return np.stack([points[:-1], points[1:]], axis=1)


def shade(colour: tuple[int, int, int], f: float) -> tuple[int, int, int]:
    """Darken (f < 1) or lighten towards white (f > 1) an RGB colour."""
    if f <= 1:
        return tuple(int(v * f) for v in colour)  # type: ignore[return-value]
    return tuple(int(v + (255 - v) * (f - 1)) for v in colour)  # type: ignore[return-value]


BOARD_SIDE = WORLD / SCALE
"""the board's side in scene units (the PointMaze scene is drawn on the same square: one camera frames both)"""


class Lines:
    """Named polylines under one scene path (executed and planned paths), each redrawn whole."""

    def __init__(self, scene: Any, root: str):
        self.scene, self.root = scene, root
        self.lines: dict[str, Any] = {}

    def set_line(self, name: str, points: np.ndarray | None, colour: tuple[int, int, int], thickness: float) -> None:
        """Draw scene points (N, 3) as the polyline ``name`` (None or under 2 points: remove it)."""
        path = f"{self.root}/{name}"
        if points is None or len(points) < 2:
            self.scene.remove_by_name(path)
            self.lines.pop(name, None)
            return
        self.lines[name] = self.scene.add_line_segments(path, polyline_segments(points), colors=colour,
                                                        thickness=thickness)

    def n_points(self, name: str) -> int:
        """Points of a drawn polyline (e.g. "agent_path", "planned_path"); 0 if not drawn."""
        h = self.lines.get(name)
        return 0 if h is None else len(h.points) + 1

    def remove_lines(self) -> None:
        for name in list(self.lines):
            self.set_line(name, None, (0, 0, 0), 0)


class Layer:
    """Scene nodes under one frame at ``root``, shown or hidden together (the PushObj board, the maze)."""

    def __init__(self, scene: Any, root: str):
        self.scene, self.root = scene, root
        self.frame = scene.add_frame(root, show_axes=False)

    @property
    def visible(self) -> bool:
        return bool(self.frame.visible)

    @visible.setter
    def visible(self, on: bool) -> None:
        self.frame.visible = on


class Board(Layer):
    """The static board: floor, walls, the green anchor pattern and the (translucent green) goal."""

    def __init__(self, scene: Any, root: str = "/board"):
        super().__init__(scene, root)
        w = BOARD_SIDE
        scene.add_box(f"{root}/floor", color=BOARD_COLOUR, dimensions=(w, w, 0.02), position=(w / 2, w / 2, -0.011),
                      cast_shadow=False)
        for name, pos, dims in (("n", (w / 2, w, 0.1), (w, 0.05, 0.2)), ("s", (w / 2, 0, 0.1), (w, 0.05, 0.2)),
                                ("e", (w, w / 2, 0.1), (0.05, w, 0.2)), ("w", (0, w / 2, 0.1), (0.05, w, 0.2))):
            scene.add_box(f"{root}/wall_{name}", color=(90, 90, 90), dimensions=dims, position=pos)
        self.goal_handles: list[Any] = []

    def clear_goal(self) -> None:
        for h in self.goal_handles:
            h.remove()
        self.goal_handles = []

    def set_goal(self, boxes: tuple, goal_state: np.ndarray) -> None:
        """Draw the goal block pose and agent position translucent green (replaces the previous goal)."""
        self.clear_goal()
        for i, (centre, dims) in enumerate(block_parts(boxes, goal_state[2:5])):
            self.goal_handles.append(self.scene.add_box(
                f"{self.root}/goal/part{i}", color=GOAL_COLOUR, dimensions=tuple(dims * [1, 1, 0.4]),
                position=tuple(centre * [1, 1, 0.4]), wxyz=tuple(yaw_wxyz(goal_state[4])), opacity=0.45,
                cast_shadow=False))
            self.goal_handles.append(self.scene.add_box(
                f"{self.root}/goal/outline{i}", color=GOAL_COLOUR, dimensions=tuple(dims), wireframe=True,
                position=tuple(centre), wxyz=tuple(yaw_wxyz(goal_state[4]))))
        self.goal_handles.append(self.scene.add_cylinder(
            f"{self.root}/goal/agent", radius=AGENT_RADIUS / SCALE, height=0.04, color=GOAL_COLOUR, opacity=0.45,
            position=tuple(to_scene(goal_state[:2], 0.02)), cast_shadow=False))

    def set_anchor(self, boxes: tuple, pose: tuple[float, float, float]) -> None:
        """The light-green anchor pattern painted on the floor (part of every observation image)."""
        for i, (centre, dims) in enumerate(block_parts(boxes, np.array(pose))):
            self.scene.add_box(f"{self.root}/anchor/part{i}", color=ANCHOR_COLOUR, dimensions=(dims[0], dims[1], 0.004),
                               position=(centre[0], centre[1], 0.0), wxyz=tuple(yaw_wxyz(pose[2])),
                               cast_shadow=False, receive_shadow=False)


class AgentDrawing(Lines):
    """One agent's block, pusher, executed trajectories and planned pusher path, in one colour."""

    def __init__(self, scene: Any, name: str, colour: tuple[int, int, int], boxes: tuple):
        super().__init__(scene, f"/agents/{name}")
        self.colour, self.boxes = colour, boxes
        self.parts = [scene.add_box(f"{self.root}/block/part{i}", color=shade(colour, 1.35),
                                    dimensions=tuple(dims))
                      for i, (_, dims) in enumerate(block_parts(boxes, np.zeros(3)))]
        self.pusher = scene.add_cylinder(f"{self.root}/pusher", radius=AGENT_RADIUS / SCALE, height=AGENT_HEIGHT,
                                         color=shade(colour, 0.8))  # viser cylinders stand along +z

    def set_state(self, state: np.ndarray) -> None:
        """Move the block boxes and the pusher to a 7-D state."""
        q = tuple(yaw_wxyz(state[4]))
        for h, (centre, _) in zip(self.parts, block_parts(self.boxes, state[2:5])):
            h.position, h.wxyz = tuple(centre), q
        self.pusher.position = tuple(to_scene(state[:2], AGENT_HEIGHT / 2))

    def _line(self, name: str, xy: np.ndarray | None, z: float, colour: tuple[int, int, int], thickness: float) -> None:
        self.set_line(name, None if xy is None else to_scene(xy, z), colour, thickness)

    def set_paths(self, agent_xy: np.ndarray | None, block_xy: np.ndarray | None,
                  planned_xy: np.ndarray | None) -> None:
        """Executed pusher and block trajectories (world px) and the planned pusher path."""
        self._line("agent_path", agent_xy, 0.03, shade(self.colour, 0.8), 0.025)
        self._line("block_path", block_xy, BLOCK_HEIGHT + 0.02, shade(self.colour, 1.2), 0.02)
        self._line("planned_path", planned_xy, 0.05, (250, 170, 20), 0.02)

    def set_track(self, track: Any, n: int) -> None:
        """Draw an :class:`~viewer.stream.AgentTrack` as of its step ``n`` (0: the start)."""
        self.set_state(track.states(n)[-1])
        self.set_paths(track.agent_xy(n), track.block_xy(n), track.steps[n - 1].planned_xy if n else None)

    def remove(self) -> None:
        for h in self.parts + [self.pusher]:
            h.remove()
        self.remove_lines()
