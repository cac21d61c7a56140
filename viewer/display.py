"""What every tab shows: the 3D board (PushObj) or maze (PointMaze) and agents, the image panels, the plots
and the status line.

:class:`Display` draws an :class:`~viewer.stream.EpisodeStream` as of any step (the latest while an
episode runs, step k for the replay slider). It only draws: running episodes is the app's worker. The
imagination panel is shown only for a model with a decoder (none ships for PointMaze).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from adajepa_mini.envs import get_shape
from adajepa_mini.envs.layouts import Layout
from adajepa_mini.envs.pushobj import ANCHOR_POSE
from adajepa_mini.mpc import Problem

from .maze_scene import BallDrawing, MazeBoard
from .plots import PlotPanel
from .scene import AgentDrawing, Board
from .spec import RunSpec
from .stream import ADAPTIVE, COLOURS, FROZEN, AgentTrack, EpisodeStream, tile, upscale

IMAGE_SCALE = 3
"""observation and goal panels are upscaled (nearest) this many times"""


def placeholder(grey: int = 200, size: int = 64) -> np.ndarray:
    """A plain grey image for an empty panel."""
    return np.full((size, size, 3), grey, np.uint8)


class Display:
    """The status line, image panels and plots (in the GUI panel) and the 3D board or maze (in the scene)."""

    def __init__(self, server: Any):
        self.server = server
        gui, scene = server.gui, server.scene
        scene.set_up_direction("+z")
        server.initial_camera.position = (2.56, -2.4, 6.2)
        server.initial_camera.look_at = (2.56, 2.3, 0.0)
        self.set_lighting(False)
        self.board = Board(scene)
        self.board.set_anchor(get_shape("T").boxes, ANCHOR_POSE)
        self.maze = MazeBoard(scene)
        self.maze.visible = False
        self.drawings: dict[str, AgentDrawing | BallDrawing] = {}
        self.status_md = gui.add_markdown("**status:** ready")
        with gui.add_folder("Images"):
            self.obs_img = gui.add_image(placeholder(), label="observation (as the model sees it)")
            self.goal_img = gui.add_image(placeholder(), label="goal")
            self.imag_img = gui.add_image(placeholder(), label="decoded imagination, now..+H")
        self.plots = PlotPanel(gui, gui.add_folder("Plots"))
        self.plots.reset((FROZEN, ADAPTIVE))

    def set_status(self, text: str) -> None:
        self.status_md.content = f"**status:** {text}"

    def set_lighting(self, nice: bool) -> None:
        """Software WebGL (no GPU) spends most of its time on the environment map and shadows: off by default."""
        self.server.scene.configure_environment_map("warehouse" if nice else None)
        self.server.scene.configure_default_lights(True, cast_shadow=nice)

    def show_env(self, env: str, layout: Layout | None = None) -> None:
        """Show the board of env family ``env`` (``pushobj`` or ``pointmaze``), and for PointMaze the walls of
        ``layout`` (None: those drawn last)."""
        with self.server.atomic():
            self.board.visible = env == "pushobj"
            self.maze.visible = env == "pointmaze"
            if layout is not None:
                self.maze.set_layout(layout)

    def prepare(self, spec: RunSpec, problem: Problem, has_decoder: bool) -> None:
        """A new run: the board or maze, the agents' drawings, the start and goal, empty plots, the start and
        goal images (drawn by the problem's env: what the model sees), the imagination panel, the status."""
        start_state, goal_state = problem.goal.start_state, problem.goal.goal_state
        maze = spec.env_key == "pointmaze"
        self.show_env(spec.env_key, problem.env.layout if maze else None)
        with self.server.atomic():
            self._remove_drawings()
            if maze:
                self.drawings = {a: BallDrawing(self.server.scene, a, COLOURS[a], problem.env.layout)
                                 for a in spec.agents}
                self.maze.set_markers(start_state, goal_state)
            else:
                boxes = get_shape(spec.shape).boxes
                self.drawings = {a: AgentDrawing(self.server.scene, a, COLOURS[a], boxes) for a in spec.agents}
                self.board.set_goal(boxes, goal_state)
            for a, d in self.drawings.items():  # at the start: no paths yet
                d.set_track(AgentTrack(a, start_state, goal_state), 0)
            self.plots.reset(spec.agents)
            env = problem.env
            self.goal_img.image = upscale(env.render_state(goal_state), IMAGE_SCALE)
            self.obs_img.image = tile([upscale(env.render_state(start_state), IMAGE_SCALE)] * len(spec.agents))
            who = " | ".join(spec.agents)
            self.obs_img.label = f"observation: {who} (as the model sees it)"
            self.imag_img.image = placeholder()
            self.imag_img.label = f"decoded imagination, now..+{spec.mpc().horizon}: {who}"
            self.imag_img.visible = has_decoder
            self.set_status(f"running {spec.mode}, {spec.planner}{' (fast)' if spec.fast else ''}, "
                            f"{spec.setting()}, seed {spec.seed} episode {spec.index}"
                            f"{'' if has_decoder else ' (no decoder: no imagination panel)'}")

    def draw(self, stream: EpisodeStream, k: int | None = None, scene: bool = True) -> None:
        """Images, plots, status and (if ``scene``) the 3D board as of step k (None: the latest)."""
        with self.server.atomic():
            for a, d in self.drawings.items():
                t = stream.tracks.get(a)
                if t is None or not scene:
                    continue
                d.set_track(t, len(t.steps) if k is None else min(k, len(t.steps)))
            imgs = stream.frames(k, scale=IMAGE_SCALE)
            if imgs["observation"] is not None:
                self.obs_img.image = imgs["observation"]
            if imgs["imagination"] is not None:
                self.imag_img.image = imgs["imagination"]
            if imgs["goal"] is not None:  # the episode's goal frame as of step k (Shift now re-renders it)
                self.goal_img.image = imgs["goal"]
            self.plots.show(stream.error_series(k), stream.success_series(k))
            self.set_status(stream.status(k))

    def clear(self) -> None:
        """Back to the empty board and panels."""
        with self.server.atomic():
            self._remove_drawings()
            self.board.clear_goal()
            self.maze.clear_markers()
            self.plots.reset((FROZEN, ADAPTIVE))
            for h in (self.obs_img, self.goal_img, self.imag_img):
                h.image = placeholder()
            self.set_status("ready")

    def _remove_drawings(self) -> None:
        for d in self.drawings.values():
            d.remove()
        self.drawings = {}
