"""What every tab shows: the 3D board and agents, the image panels, the plots and the status line.

:class:`Display` draws an :class:`~viewer.stream.EpisodeStream` as of any step (the latest while an
episode runs, step k for the replay slider). It only draws: running episodes is the app's worker.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from adajepa_mini.envs import PushObjEnv, get_shape
from adajepa_mini.envs.pushobj import ANCHOR_POSE

from .plots import PlotPanel
from .scene import AgentDrawing, Board
from .spec import RunSpec
from .stream import ADAPTIVE, COLOURS, FROZEN, EpisodeStream, tile, upscale

IMAGE_SCALE = 3
"""observation and goal panels are upscaled (nearest) this many times"""


def placeholder(grey: int = 200, size: int = 64) -> np.ndarray:
    """A plain grey image for an empty panel."""
    return np.full((size, size, 3), grey, np.uint8)


class Display:
    """The status line, image panels and plots (in the GUI panel) and the 3D board (in the scene)."""

    def __init__(self, server: Any, has_decoder: bool):
        self.server, self.has_decoder = server, has_decoder
        gui, scene = server.gui, server.scene
        scene.set_up_direction("+z")
        server.initial_camera.position = (2.56, -2.4, 6.2)
        server.initial_camera.look_at = (2.56, 2.3, 0.0)
        self.set_lighting(False)
        self.board = Board(scene)
        self.board.set_anchor(get_shape("T").boxes, ANCHOR_POSE)
        self.drawings: dict[str, AgentDrawing] = {}
        self.status_md = gui.add_markdown("**status:** ready")
        with gui.add_folder("Images"):
            self.obs_img = gui.add_image(placeholder(), label="observation (as the model sees it)")
            self.goal_img = gui.add_image(placeholder(), label="goal")
            note = "" if has_decoder else " (no decoder found)"
            self.imag_img = gui.add_image(placeholder(), label=f"decoded imagination, now..+H{note}")
        self.plots = PlotPanel(gui, gui.add_folder("Plots"))
        self.plots.reset((FROZEN, ADAPTIVE))

    def set_status(self, text: str) -> None:
        self.status_md.content = f"**status:** {text}"

    def set_lighting(self, nice: bool) -> None:
        """Software WebGL (no GPU) spends most of its time on the environment map and shadows: off by default."""
        self.server.scene.configure_environment_map("warehouse" if nice else None)
        self.server.scene.configure_default_lights(True, cast_shadow=nice)

    def prepare(self, spec: RunSpec, start_state: np.ndarray, goal_state: np.ndarray) -> None:
        """A new run: the agents' drawings, the goal, empty plots, the start and goal images, the status."""
        boxes = get_shape(spec.shape).boxes
        with self.server.atomic():
            self._remove_drawings()
            self.drawings = {a: AgentDrawing(self.server.scene, a, COLOURS[a], boxes) for a in spec.agents}
            self.board.set_goal(boxes, goal_state)
            for d in self.drawings.values():
                d.set_state(start_state)
                d.set_paths(None, None, None)
            self.plots.reset(spec.agents)
            env = PushObjEnv(shape=spec.shape, shift=spec.shift, shift_level=spec.shift_level)
            self.goal_img.image = upscale(env.render_state(goal_state), IMAGE_SCALE)
            self.obs_img.image = tile([upscale(env.render_state(start_state), IMAGE_SCALE)] * len(spec.agents))
            self.imag_img.image = placeholder()
            who = " | ".join(spec.agents)
            self.obs_img.label = f"observation: {who} (as the model sees it)"
            self.imag_img.label = (f"decoded imagination, now..+{spec.mpc().horizon}: {who}" if self.has_decoder
                                   else "decoded imagination (no decoder found)")
            self.set_status(f"running {spec.mode}, {spec.planner}{' (fast)' if spec.fast else ''}, "
                            f"{spec.shape}{' / ' + spec.shift if spec.shift else ''}, seed {spec.seed} "
                            f"episode {spec.index}")

    def draw(self, stream: EpisodeStream, k: int | None = None, scene: bool = True) -> None:
        """Images, plots, status and (if ``scene``) the 3D board as of step k (None: the latest)."""
        with self.server.atomic():
            for a, d in self.drawings.items():
                t = stream.tracks.get(a)
                if t is None or not scene:
                    continue
                n = len(t.steps) if k is None else min(k, len(t.steps))
                d.set_state(t.states(n)[-1])
                d.set_paths(t.agent_xy(n), t.block_xy(n), t.steps[n - 1].planned_xy if n else None)
            imgs = stream.frames(k, scale=IMAGE_SCALE)
            if imgs["observation"] is not None:
                self.obs_img.image = imgs["observation"]
            if imgs["imagination"] is not None:
                self.imag_img.image = imgs["imagination"]
            self.plots.show(stream.error_series(k), stream.success_series(k))
            self.set_status(stream.status(k))

    def clear(self) -> None:
        """Back to the empty board and panels."""
        with self.server.atomic():
            self._remove_drawings()
            self.board.clear_goal()
            self.plots.reset((FROZEN, ADAPTIVE))
            for h in (self.obs_img, self.goal_img, self.imag_img):
                h.image = placeholder()
            self.set_status("ready")

    def _remove_drawings(self) -> None:
        for d in self.drawings.values():
            d.remove()
        self.drawings = {}
