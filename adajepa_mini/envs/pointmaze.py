"""PointMaze: a force-driven ball in a maze (MuJoCo), with mass and damping shifts; pixel + proprio obs.

Physics as the reference (D4RL maze2d / gymnasium-robotics ``point.xml``): timestep 0.01 s, Euler, no
gravity, 5 physics steps per env step (0.05 s); the ball is a sphere of radius 0.1 and density 1000
(mass 4/3 pi 0.1^3 1000 = 4.19) on two slide joints with damping 1, driven by two motors of gear 100
with control in [-1, 1]; frictionless contacts (condim 1), 20 solver iterations; walls are 1 x 1 x 0.4
boxes, one per wall cell (coordinates: :mod:`adajepa_mini.envs.layouts`). As there, the velocity is
clipped to +-5 at the start of every env step, so a reported velocity can exceed 5 by one step's
acceleration (at most :data:`MAX_SPEED` over the allowed masses).

Why a small MJCF string of our own rather than gymnasium-robotics' ``PointMazeEnv``: the same model
(a test steps both with the same controls and compares the trajectories) compiles in 2-3 ms from a string
instead of about 65 ms through a temporary file that gymnasium-robotics writes and never deletes (a new
layout needs a new model), and the env steps MuJoCo directly (one call per physics step, no wrapper
stack). Its ground plane is left out: with condim 1 and no vertical joint its contact moves nothing.

Observations: ``pixels`` is a top-down view drawn from the state with NumPy (no OpenGL): floor, walls
and the ball as an anti-aliased disc of radius 0.2 (the reference renders the ball as a site of that
radius; the 0.1 collision sphere would be under a pixel at 64 px). Nothing shows the goal.
``proprio`` is position and velocity; ``info["state"]`` is (x, y, vx, vy) in float64.

Dynamics shifts (continuous knobs, same id): ``mass_scale`` multiplies the ball's mass and inertia
(then ``mujoco.mj_setConst`` recomputes the constants that depend on them; 0.2 is the paper's low mass)
and ``damping_scale`` the joint damping (20 is the paper's high damping); ranges in
:data:`MASS_SCALE_RANGE` and :data:`DAMPING_SCALE_RANGE`.
"""
from __future__ import annotations

import math

import gymnasium as gym
import mujoco
import numpy as np

from ..validation import check_action, check_number, check_vector
from .goal_env import GoalEnv
from .layouts import MEDIUM_JITTER, MEDIUM_MAZE, Layout, cell_to_xy, get_layout, open_cells, xy_to_cell
from .pushobj import IMAGE_SIZE_RANGE

TIMESTEP = 0.01
FRAME_SKIP = 5
JOINT_DAMPING = 1.0
BALL_RADIUS = 0.1
BALL_DENSITY = 1000.0
BALL_MASS = BALL_DENSITY * 4.0 / 3.0 * math.pi * BALL_RADIUS**3
GEAR = 100.0
VELOCITY_CLIP = 5.0
WALL_HEIGHT = 0.4
SOLVER_ITERATIONS = 20
SUCCESS_DISTANCE = 0.5
BALL_DRAW_RADIUS = 0.2

MASS_SCALE_RANGE = (0.1, 10.0)
"""closed range of ``mass_scale`` (0.2 = the paper's low mass)"""
DAMPING_SCALE_RANGE = (0.0, 100.0)
"""closed range of ``damping_scale`` (20 = the paper's high damping; 0 = no damping)"""
MAX_SPEED = 30.0
"""a bound on the reported speed per axis (observation space, state checks): the clip plus one step of
full force on the lightest ball is 5 + 0.05 * 100 / 0.419 = 16.9; the rest is room for a wall's rebound"""
STATE_FIELDS = ("x", "y", "vx", "vy")

FLOOR_COLOUR = (51, 76, 102)    # the reference's ground checker (0.2, 0.3, 0.4)
WALL_COLOUR = (178, 127, 76)    # the reference's blocks (0.7, 0.5, 0.3)
BALL_COLOUR = (76, 153, 76)     # the reference's ball site (0.3, 0.6, 0.3)


def success(state: np.ndarray, goal: np.ndarray) -> np.ndarray | bool:
    """||position - goal position||_2 < 0.5 on 4-D states (batched over leading dims)."""
    d = np.linalg.norm(np.asarray(state, np.float64)[..., :2] - np.asarray(goal, np.float64)[..., :2], axis=-1)
    out = d < SUCCESS_DISTANCE
    return bool(out) if out.ndim == 0 else out


def maze_xml(layout: Layout) -> str:
    """The MJCF model of ``layout``: the reference's ball, motors and options, one box per wall cell."""
    walls = "\n".join(
        f'    <geom type="box" pos="{x:g} {y:g} {WALL_HEIGHT / 2:g}" size="0.5 0.5 {WALL_HEIGHT / 2:g}"/>'
        for (x, y) in (cell_to_xy(layout, r, c) for r, row in enumerate(layout) for c, v in enumerate(row) if v))
    return f"""<mujoco model="pointmaze">
  <compiler inertiafromgeom="true" angle="radian"/>
  <option timestep="{TIMESTEP}" gravity="0 0 0" iterations="{SOLVER_ITERATIONS}" integrator="Euler"/>
  <default>
    <joint damping="{JOINT_DAMPING}" limited="false"/>
    <geom friction=".5 .1 .1" density="{BALL_DENSITY}" margin="0.002" condim="1" contype="1" conaffinity="1"/>
  </default>
  <worldbody>
{walls}
    <body name="ball">
      <geom name="ball" type="sphere" size="{BALL_RADIUS}"/>
      <joint name="ball_x" type="slide" axis="1 0 0"/>
      <joint name="ball_y" type="slide" axis="0 1 0"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="ball_x" ctrlrange="-1 1" ctrllimited="true" gear="{GEAR}"/>
    <motor joint="ball_y" ctrlrange="-1 1" ctrllimited="true" gear="{GEAR}"/>
  </actuator>
</mujoco>"""


class PointMazeEnv(GoalEnv):
    """Drive a ball through a maze with 2-D force actions; pixel + proprio observations.

    Args:
        maze: ``"medium"`` or a layout (a list of equal-length rows of 0 = open / 1 = wall with a wall
            border; see :func:`~adajepa_mini.envs.layouts.check_layout`).
        mass_scale: ball mass factor in :data:`MASS_SCALE_RANGE`.
        damping_scale: joint damping factor in :data:`DAMPING_SCALE_RANGE`.
        image_size: side of the rendered observation in pixels, in ``IMAGE_SIZE_RANGE``.
        render_mode: None or ``"rgb_array"`` (``render()`` returns the current observation image).

    Every argument is checked before any work; a bad one raises a ValueError naming it, its value and
    the valid choices or range.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / (TIMESTEP * FRAME_SKIP))}
    success = staticmethod(success)

    def __init__(self, maze: object = "medium", mass_scale: float = 1.0, damping_scale: float = 1.0,
                 image_size: int = 64, render_mode: str | None = None):
        self.layout = get_layout(maze)
        self.objective_key = "medium" if self.layout == MEDIUM_MAZE else "diverse"
        check_number("mass_scale", mass_scale, *MASS_SCALE_RANGE)          # checked before any work
        check_number("damping_scale", damping_scale, *DAMPING_SCALE_RANGE)
        self.image_size = check_number("image_size", image_size, *IMAGE_SIZE_RANGE, integer=True)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unknown render_mode {render_mode!r}; valid: None, 'rgb_array'")
        self.render_mode = render_mode
        h, w = len(self.layout), len(self.layout[0])
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8),
            "proprio": gym.spaces.Box(np.array([-w / 2, -h / 2, -MAX_SPEED, -MAX_SPEED], np.float32),
                                      np.array([w / 2, h / 2, MAX_SPEED, MAX_SPEED], np.float32)),
        })
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.goal_state: np.ndarray | None = None
        self._open = open_cells(self.layout)
        self.model = mujoco.MjModel.from_xml_string(maze_xml(self.layout))
        self.data = mujoco.MjData(self.model)
        self._ball = self.model.body("ball").id
        self._base_mass = float(self.model.body_mass[self._ball])
        self._base_inertia = self.model.body_inertia[self._ball].copy()
        self._base_damping = self.model.dof_damping.copy()
        self.set_dynamics(mass_scale, damping_scale)
        self._init_drawing()

    # ----------------------------------------------------------------- physics
    def set_dynamics(self, mass_scale: float = 1.0, damping_scale: float = 1.0) -> None:
        """Scale the ball's mass (and inertia) and the joint damping from the reference values."""
        mass_scale = check_number("mass_scale", mass_scale, *MASS_SCALE_RANGE)
        self.damping_scale = check_number("damping_scale", damping_scale, *DAMPING_SCALE_RANGE)
        self.mass_scale = mass_scale
        self.model.body_mass[self._ball] = self._base_mass * self.mass_scale
        self.model.body_inertia[self._ball] = self._base_inertia * self.mass_scale
        self.model.dof_damping[:] = self._base_damping * self.damping_scale
        mujoco.mj_setConst(self.model, self.data)  # recompute what depends on the mass

    def check_state(self, state: object, option: str = "state") -> np.ndarray:
        """A float64 (4,) copy of ``state`` if it is 4 finite numbers (x, y, vx, vy) with the ball
        overlapping the maze's free space and |v| <= :data:`MAX_SPEED` per axis, else a ValueError."""
        h, w = len(self.layout), len(self.layout[0])
        bounds = ((-w / 2, w / 2), (-h / 2, h / 2), (-MAX_SPEED, MAX_SPEED), (-MAX_SPEED, MAX_SPEED))
        arr = check_vector(option, state, STATE_FIELDS, bounds)
        if not self._in_free_space(arr[0], arr[1]):
            r, c = xy_to_cell(self.layout, arr[0], arr[1])
            raise ValueError(f"{option}: position ({arr[0]:g}, {arr[1]:g}) is inside a wall (cell row {r}, col {c}); "
                             f"the ball's centre must be within {BALL_RADIUS:g} of an open cell")
        return arr

    def _in_free_space(self, x: float, y: float) -> bool:
        """Whether a ball centred at (x, y) overlaps an open cell (a wall may be pressed in a little)."""
        h, w = len(self.layout), len(self.layout[0])
        row, col = xy_to_cell(self.layout, x, y)
        for r in range(max(row - 1, 0), min(row + 2, h)):
            for c in range(max(col - 1, 0), min(col + 2, w)):
                if self.layout[r][c] == 0:
                    cx, cy = cell_to_xy(self.layout, r, c)
                    if math.hypot(max(abs(x - cx) - 0.5, 0.0), max(abs(y - cy) - 0.5, 0.0)) <= BALL_RADIUS:
                        return True
        return False

    def get_state(self) -> np.ndarray:
        """The 4-D state: x, y, vx, vy."""
        return np.concatenate([self.data.qpos, self.data.qvel])

    def set_state(self, state: object) -> None:
        """Place the ball exactly; the state is checked first (:meth:`check_state`)."""
        state = self.check_state(state)
        self.data.qpos[:] = state[:2]
        self.data.qvel[:] = state[2:]
        self.data.time = 0.0
        mujoco.mj_forward(self.model, self.data)

    def reset_randomly(self) -> None:
        """Place the ball in a random open cell, jittered by +-0.25 (as gymnasium-robotics), at rest."""
        r, c = self._open[self.np_random.integers(len(self._open))]
        xy = cell_to_xy(self.layout, r, c) + self.np_random.uniform(-MEDIUM_JITTER, MEDIUM_JITTER, 2)
        self.set_state(np.array([*xy, 0.0, 0.0]))

    def simulate(self, action) -> int:
        """Advance the physics by one env step without rendering; returns the physics steps (of 5) in
        which the ball touched a wall.

        ``action`` must be 2 finite numbers; finite values outside [-1, 1]^2 are clipped to it, NaN and
        +-inf are refused with a ValueError and nothing changes (as in PushObj). The velocity is clipped
        to +-5 first, as in the reference.
        """
        self.data.ctrl[:] = check_action(action, "fx, fy")
        np.clip(self.data.qvel, -VELOCITY_CLIP, VELOCITY_CLIP, out=self.data.qvel)
        contacts = 0
        for _ in range(FRAME_SKIP):
            mujoco.mj_step(self.model, self.data)
            contacts += self.data.ncon > 0
        return contacts

    # --------------------------------------------------------------- rendering
    def _init_drawing(self) -> None:
        """Precompute the floor-and-walls image and the world-to-pixel map (pixel centres at i + 0.5)."""
        n, h, w = self.image_size, len(self.layout), len(self.layout[0])
        self._px_per_cell = n / max(h, w)
        self._origin = ((n - w * self._px_per_cell) / 2, (n - h * self._px_per_cell) / 2)
        centres = (np.arange(n) + 0.5)
        cols = np.floor((centres - self._origin[0]) / self._px_per_cell).astype(int)
        rows = np.floor((centres - self._origin[1]) / self._px_per_cell).astype(int)
        grid = np.pad(np.array(self.layout, bool), 1, constant_values=True)  # outside the layout: wall
        wall = grid[np.clip(rows + 1, 0, h + 1)[:, None], np.clip(cols + 1, 0, w + 1)[None, :]]
        self._background = np.where(wall[..., None], np.array(WALL_COLOUR, np.uint8), np.array(FLOOR_COLOUR, np.uint8))
        self._ball_rgb = np.array(BALL_COLOUR, np.float32)

    @property
    def background(self) -> np.ndarray:
        """The floor-and-walls image every frame is drawn on (a copy)."""
        return self._background.copy()

    def to_pixels(self, x: float, y: float) -> tuple[float, float]:
        """Image coordinates (u right, v down; pixel i spans [i, i + 1]) of world point (x, y)."""
        h, w = len(self.layout), len(self.layout[0])
        return (self._origin[0] + (x + w / 2) * self._px_per_cell, self._origin[1] + (h / 2 - y) * self._px_per_cell)

    def render_state(self, state: np.ndarray, clean: bool = True) -> np.ndarray:
        """Draw a state as a uint8 HxWx3 image (``clean`` is accepted for PushObj's signature: PointMaze
        has no visual shifts)."""
        img = self._background.copy()
        u, v = self.to_pixels(float(state[0]), float(state[1]))
        r = BALL_DRAW_RADIUS * self._px_per_cell
        n = self.image_size
        i0, i1 = max(int(v - r - 1), 0), min(int(v + r + 2), n)
        j0, j1 = max(int(u - r - 1), 0), min(int(u + r + 2), n)
        if i0 >= i1 or j0 >= j1:
            return img
        dv = np.arange(i0, i1) + 0.5 - v
        du = np.arange(j0, j1) + 0.5 - u
        cover = np.clip(r + 0.5 - np.sqrt(dv[:, None] ** 2 + du[None, :] ** 2), 0.0, 1.0)[..., None]
        patch = img[i0:i1, j0:j1].astype(np.float32)
        img[i0:i1, j0:j1] = (patch + cover * (self._ball_rgb - patch) + 0.5).astype(np.uint8)
        return img

    def observe(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """The observation of a state: its frame and (x, y, vx, vy) as float32."""
        return {"pixels": self.render_state(state), "proprio": state.astype(np.float32)}
