"""PushObj: the PushT pushing task (pymunk 7) with a choice of block shapes and test-time shifts.

Physics follows the PushT design (Diffusion Policy / DINO-WM): a 512 x 512 world with walls at
5..506, zero gravity, ``space.damping = 0`` (pymunk keeps that fraction of velocity per second, so the
block stops as soon as it is not pushed: quasi-static), 100 Hz physics and 10 Hz control. The agent is
a kinematic circle (r = 15) driven by PD control (k_p = 100, k_v = 20) toward ``position + 100 * a``
for a relative action ``a`` in [-1, 1]^2 (the target is clamped so the agent stays inside the walls,
since a kinematic body is not stopped by static walls). The block has mass 1.

Two physics options (:data:`PHYSICS_DEFAULTS`; recorded in a dataset's ``env_config`` and so in every
checkpoint trained on it):

- ``contact_friction`` in :data:`CONTACT_FRICTION_RANGE`: the Coulomb coefficient of pusher-block
  contact. Default 0 (frictionless), as in the whole PushT lineage (Diffusion Policy, gym-pusht, DINO-WM),
  which writes ``friction = 1`` on the *Body*, an attribute pymunk ignores. Block-wall contact is always
  frictionless. Data and checkpoints that record no friction were made with 1
  (:data:`UNRECORDED_CONTACT_FRICTION`; see :func:`recorded_physics`).
- ``inertia`` in :data:`INERTIA_MODELS`: ``"true"`` (default) gives the block its true centre of gravity
  and moment of inertia (:attr:`Shape.centroid`, :meth:`Shape.moment`); ``"lineage"`` the lineage's
  (:attr:`Shape.lineage_centroid`, :meth:`Shape.lineage_moment`: for T, (0, 45) and 3000 instead of
  (0, 40.7) and 1931.6).

State (7-D): agent x, y, block x, y, block angle, agent vx, vy. The block position is its local
origin (for T: the middle of the bar's top edge), not its centre of gravity.

Inputs are checked at the boundary (see ``docs/validation.md``): constructor kwargs against
:data:`IMAGE_SIZE_RANGE`, :data:`~adajepa_mini.envs.shifts.SHIFT_LEVEL_RANGES`,
:data:`CONTACT_FRICTION_RANGE` and :data:`INERTIA_MODELS`, reset and goal states against
:data:`STATE_RANGES`, actions for finiteness (see :meth:`PushObjEnv.simulate`).
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
import pymunk
from PIL import Image, ImageDraw

from ..validation import check_action, check_choice, check_number, check_vector
from .goal_env import RESET_OPTIONS, GoalEnv  # noqa: F401  (RESET_OPTIONS: kept importable here)
from .shapes import Shape, get_shape
from .shifts import COLOUR_SHIFTS, apply_pixel_shift, check_shift

WORLD = 512.0
WALL_LO, WALL_HI = 5.0, 506.0
AGENT_RADIUS = 15.0
K_P, K_V = 100.0, 20.0
SIM_HZ, CONTROL_HZ = 100, 10
ACTION_SCALE = 100.0
MAX_SPEED = 1.0e4  # a loose bound on the agent's speed (px/s) for the observation space
ANCHOR_POSE = (256.0, 256.0, math.pi / 4)
SUCCESS_POS_TOL = 20.0
SUCCESS_ANGLE_TOL = math.pi / 9
IMAGE_SIZE_RANGE = (8, 1024)
"""valid ``image_size`` (pixels per side; the world is 512 px, so 1024 is already 2 px per unit)"""
CONTACT_FRICTION_RANGE = (0.0, 2.0)
"""valid ``contact_friction``: the pusher-block Coulomb coefficient (0 frictionless, 1 the data before it was
an option; pymunk takes any value >= 0, rubber on rubber is about 1-2)"""
INERTIA_MODELS = ("true", "lineage")
"""valid ``inertia``: the block's true centre of gravity and moment, or the PushT lineage's"""
PHYSICS_DEFAULTS: dict[str, Any] = {"contact_friction": 0.0, "inertia": "true"}
"""the physics options of a new env or dataset: frictionless pusher-block contact (like the PushT lineage), the
true inertia"""
UNRECORDED_CONTACT_FRICTION = 1.0
"""the pusher-block friction of a dataset or checkpoint that records none: every one made before friction became
an option (the shipped models and all results until then) was collected with friction 1"""
UNRECORDED_PHYSICS: dict[str, Any] = {"contact_friction": UNRECORDED_CONTACT_FRICTION, "inertia": "true"}
"""the physics of a record (dataset ``env_config``, checkpoint ``dataset`` entry) that names none of the options"""
STATE_FIELDS = ("agent_x", "agent_y", "block_x", "block_y", "block_angle", "agent_vx", "agent_vy")
STATE_RANGES = {
    "agent_x": (0.0, WORLD), "agent_y": (0.0, WORLD),                  # the proprio observation space
    "block_x": (-WORLD / 2, 1.5 * WORLD), "block_y": (-WORLD / 2, 1.5 * WORLD),
    "block_angle": (-1000.0, 1000.0),                                 # radians, wrapped on output
    "agent_vx": (-MAX_SPEED, MAX_SPEED), "agent_vy": (-MAX_SPEED, MAX_SPEED),
}
"""closed range of each 7-D state field accepted by ``reset`` / ``set_state`` and for goal states. The
block's reference point may leave the world by part of a block (recorded data reaches -51 and 548 px:
the kinematic pusher can press a block into a wall), so it gets half a world of margin."""
_STATE_BOUNDS = tuple(STATE_RANGES[f] for f in STATE_FIELDS)

WHITE = (255, 255, 255)
BLOCK_COLOUR = (119, 136, 153)   # LightSlateGray
AGENT_COLOUR = (65, 105, 225)    # RoyalBlue
ANCHOR_COLOUR = (144, 238, 144)  # LightGreen
RED = (255, 0, 0)

_AGENT_CT, _BLOCK_CT, _WALL_CT = 1, 2, 3


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def check_state(state: object, option: str = "state") -> np.ndarray:
    """A float64 (7,) copy of ``state`` if it is 7 finite numbers inside :data:`STATE_RANGES`, else a
    ValueError naming ``option``, the field, its value and its range."""
    return check_vector(option, state, STATE_FIELDS, _STATE_BOUNDS)


def check_physics(contact_friction: object = PHYSICS_DEFAULTS["contact_friction"],
                  inertia: object = PHYSICS_DEFAULTS["inertia"], prefix: str = "") -> dict[str, Any]:
    """The physics options as a checked dict (``contact_friction`` in :data:`CONTACT_FRICTION_RANGE`,
    ``inertia`` one of :data:`INERTIA_MODELS`), else a ValueError naming ``prefix`` + the option."""
    return {"contact_friction": check_number(f"{prefix}contact_friction", contact_friction, *CONTACT_FRICTION_RANGE),
            "inertia": check_choice(f"{prefix}inertia", inertia, INERTIA_MODELS, kind="inertia model")}


def recorded_physics(record: Mapping[str, Any] | None, what: str = "record") -> dict[str, Any]:
    """The physics a record was made with: its ``contact_friction`` and ``inertia`` entries, each missing one
    from :data:`UNRECORDED_PHYSICS` (a record from before the options: friction 1, true inertia), checked.

    ``record``: a dataset's ``env_config`` or ``config``, a checkpoint's ``dataset`` entry (None: nothing
    recorded); ``what`` names it in an error."""
    record = record or {}
    return check_physics(**{k: record.get(k, v) for k, v in UNRECORDED_PHYSICS.items()}, prefix=f"{what}: ")


def success(state: np.ndarray, goal: np.ndarray) -> np.ndarray | bool:
    """The official PushT criterion on 7-D states (batched over leading dims).

    Success when ||(agent x, y, block x, y) - goal||_2 < 20 and the wrapped block-angle error < pi/9.
    """
    state, goal = np.asarray(state, dtype=np.float64), np.asarray(goal, dtype=np.float64)
    pos_err = np.linalg.norm(state[..., :4] - goal[..., :4], axis=-1)
    ang_err = np.abs(wrap_angle(state[..., 4] - goal[..., 4]))
    out = (pos_err < SUCCESS_POS_TOL) & (ang_err < SUCCESS_ANGLE_TOL)
    return bool(out) if out.ndim == 0 else out


class PushObjEnv(GoalEnv):
    """Push a rigid block of a chosen shape with a round pusher; pixel + proprio observations.

    Args:
        shape: one of ``T, L, Z, +, I, smallT, square``.
        shift: None or one of ``blur, snp1, snp5, dark, red_block, red_anchor, red_agent``.
        shift_level: strength of a pixel shift in :data:`~adajepa_mini.envs.shifts.SHIFT_LEVEL_RANGES`
            (see :mod:`adajepa_mini.envs.shifts`); None = paper level; refused for other shifts.
        image_size: side of the rendered observation in pixels, in :data:`IMAGE_SIZE_RANGE`.
        render_mode: None or ``"rgb_array"`` (``render()`` returns the current observation image).
        contact_friction: pusher-block friction coefficient in :data:`CONTACT_FRICTION_RANGE` (default 0:
            frictionless, like the PushT lineage; the data before this option used 1).
        inertia: ``"true"`` (the block's true centre of gravity and moment) or ``"lineage"`` (the PushT
            lineage's; see :meth:`Shape.lineage_moment`).

    Every argument is checked before any work; a bad one raises a ValueError naming it, its value and
    the valid choices or range.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}
    check_state = staticmethod(check_state)
    success = staticmethod(success)

    def __init__(self, shape: str = "T", shift: str | None = None, shift_level: float | None = None,
                 image_size: int = 64, render_mode: str | None = None,
                 contact_friction: float = PHYSICS_DEFAULTS["contact_friction"],
                 inertia: str = PHYSICS_DEFAULTS["inertia"]):
        self.shape: Shape = get_shape(shape)
        self.shift_level = check_shift(shift, shift_level)
        self.shift = shift
        image_size = check_number("image_size", image_size, *IMAGE_SIZE_RANGE, integer=True)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unknown render_mode {render_mode!r}; valid: None, 'rgb_array'")
        physics = check_physics(contact_friction, inertia)
        self.contact_friction: float = physics["contact_friction"]
        self.inertia: str = physics["inertia"]
        self.image_size = image_size
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8),
            "proprio": gym.spaces.Box(np.array([0, 0, -MAX_SPEED, -MAX_SPEED], np.float32),
                                      np.array([WORLD, WORLD, MAX_SPEED, MAX_SPEED], np.float32)),
        })
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.goal_state: np.ndarray | None = None
        self._local_polys = np.stack(self.shape.polygons)  # (boxes, 4, 2)
        self.set_shift(shift, self.shift_level)
        self._build_space()

    def set_shift(self, shift: str | None, shift_level: float | None = None) -> None:
        """Switch the visual shift (None: clean camera) for every frame rendered from now on.

        Checked as in the constructor (an unknown shift or a bad level raises a ValueError and changes
        nothing). Frames already returned keep their look; the physics and the RNG are untouched. A colour
        shift recolours the objects (and the anchor of the background), a pixel shift post-processes each
        frame. ``mpc.run_episodes`` uses it to switch a shift on at an MPC step (``evaluate --shift-at``).
        """
        level = check_shift(shift, shift_level)
        self.shift, self.shift_level = shift, level
        self._colours = {"block": BLOCK_COLOUR, "agent": AGENT_COLOUR, "anchor": ANCHOR_COLOUR}
        if shift in COLOUR_SHIFTS:
            self._colours[shift.removeprefix("red_")] = RED
        self._background = self._draw_background()

    # ----------------------------------------------------------------- physics
    @property
    def physics(self) -> dict[str, Any]:
        """The physics options of this env (``PushObjEnv(shape, **env.physics)`` builds the same physics)."""
        return {"contact_friction": self.contact_friction, "inertia": self.inertia}

    def _build_space(self) -> None:
        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        self.space.damping = 0.0
        walls = [((WALL_LO, WALL_HI), (WALL_LO, WALL_LO)), ((WALL_LO, WALL_LO), (WALL_HI, WALL_LO)),
                 ((WALL_HI, WALL_LO), (WALL_HI, WALL_HI)), ((WALL_LO, WALL_HI), (WALL_HI, WALL_HI))]
        for a, b in walls:
            seg = pymunk.Segment(self.space.static_body, a, b, 2.0)
            seg.collision_type = _WALL_CT
            self.space.add(seg)
        self.agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        circle = pymunk.Circle(self.agent, AGENT_RADIUS)
        # pymunk's contact friction is the product of the two shapes' frictions: the block's are 1, so the
        # pusher-block coefficient is the pusher's; the walls keep pymunk's default 0 (block-wall frictionless).
        circle.friction = self.contact_friction
        circle.collision_type = _AGENT_CT
        self.space.add(self.agent, circle)
        mass = 1.0
        true = self.inertia == "true"
        self.block = pymunk.Body(mass, self.shape.moment(mass) if true else self.shape.lineage_moment(mass))
        self.block.center_of_gravity = tuple(self.shape.centroid if true else self.shape.lineage_centroid)
        self.block_shapes = []
        for poly in self.shape.polygons:
            s = pymunk.Poly(self.block, [tuple(p) for p in poly])
            s.friction = 1.0
            s.collision_type = _BLOCK_CT
            self.block_shapes.append(s)
        self.space.add(self.block, *self.block_shapes)
        self._touching = False
        self.space.on_collision(_AGENT_CT, _BLOCK_CT, post_solve=self._on_contact)

    def _on_contact(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        self._touching = True

    def get_state(self) -> np.ndarray:
        """The 7-D state: agent x, y, block x, y, block angle (wrapped), agent vx, vy."""
        (ax, ay), (bx, by), (vx, vy) = self.agent.position, self.block.position, self.agent.velocity
        angle = (self.block.angle + math.pi) % (2 * math.pi) - math.pi
        return np.array([ax, ay, bx, by, angle, vx, vy], dtype=np.float64)

    def set_state(self, state: np.ndarray) -> None:
        """Place agent and block exactly (pymunk's contact caches are lost, as in the reference).

        The state is checked first (:func:`check_state`: 7 finite numbers inside :data:`STATE_RANGES`).
        """
        state = check_state(state)
        self.agent.position = (state[0], state[1])
        self.agent.velocity = (state[5], state[6])
        self.block.angle = state[4]          # the angle first: it rotates about the centre of gravity
        self.block.position = (state[2], state[3])
        self.block.velocity = (0.0, 0.0)
        self.block.angular_velocity = 0.0
        self.space.reindex_shapes_for_body(self.block)
        self.space.reindex_shapes_for_body(self.agent)

    def reset_randomly(self) -> np.ndarray:
        """Place agent and block at random, the agent off the block, at rest (reference ranges)."""
        rng = self.np_random
        while True:
            s = np.array([*rng.uniform(50, 450, 2), *rng.uniform(100, 400, 2),
                          rng.uniform(-np.pi, np.pi), 0.0, 0.0])
            self.set_state(s)
            if all(sh.point_query(tuple(s[:2])).distance > AGENT_RADIUS + 2 for sh in self.block_shapes):
                return s

    # --------------------------------------------------------------- rendering
    def _polygons_px(self, x: float, y: float, angle: float) -> list[list[float]]:
        """The block's boxes at pose (x, y, angle) in image pixels, each as a flat [x0, y0, ...] list."""
        c, s = math.cos(angle), math.sin(angle)
        k = self.image_size / WORLD
        rot = np.array([[c * k, s * k], [-s * k, c * k]])
        # PIL puts pixel centres at integer coordinates: shift by half a pixel so that a box covers
        # exactly the pixels whose centres it contains (rendered area = true area).
        pts = self._local_polys @ rot + np.array([x * k - 0.5, y * k - 0.5])
        return pts.reshape(len(pts), -1).tolist()

    def _draw_background(self, clean: bool = False) -> Image.Image:
        img = Image.new("RGB", (self.image_size, self.image_size), WHITE)
        draw = ImageDraw.Draw(img)
        colour = ANCHOR_COLOUR if clean else self._colours["anchor"]
        for poly in self._polygons_px(*ANCHOR_POSE):
            draw.polygon(poly, fill=colour)
        return img

    def render_state(self, state: np.ndarray, clean: bool = False) -> np.ndarray:
        """Draw a state as a uint8 HxWx3 image; the env's shift is applied unless ``clean``."""
        n = self.image_size
        img = (self._draw_background(clean=True) if clean else self._background).copy()
        draw = ImageDraw.Draw(img)
        colours = self._colours if not clean else {"block": BLOCK_COLOUR, "agent": AGENT_COLOUR}
        for poly in self._polygons_px(state[2], state[3], state[4]):
            draw.polygon(poly, fill=colours["block"])
        k = n / WORLD
        ax, ay, r = state[0] * k - 0.5, state[1] * k - 0.5, AGENT_RADIUS * k
        draw.ellipse((ax - r, ay - r, ax + r, ay + r), fill=colours["agent"])
        pixels = np.asarray(img)
        if clean:
            return pixels
        return apply_pixel_shift(pixels, self.shift, self.shift_level, self.np_random)

    # --------------------------------------------------------------------- API
    def observe(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """The observation of a state: its (shifted) frame and the agent's x, y, vx, vy."""
        return {"pixels": self.render_state(state),
                "proprio": np.array([state[0], state[1], state[5], state[6]], dtype=np.float32)}

    def simulate(self, action) -> int:
        """Advance the physics by one env step (10 substeps) without rendering; returns contact substeps.

        ``action`` must be 2 finite numbers. Finite values outside the action space [-1, 1]^2 are clipped
        to it (as always: planners rely on it, and clipping a finite number is well defined). NaN and
        +-inf are refused with a ValueError instead: ``np.clip`` passes NaN through, which would make the
        pymunk state NaN for good, and a non-finite action means a bug upstream (a diverged planner or
        model) that a silent clip would hide. Nothing changes when an action is refused.
        """
        dx, dy = check_action(action)
        lo, hi = WALL_LO + AGENT_RADIUS, WALL_HI - AGENT_RADIUS
        px, py = self.agent.position
        vx, vy = self.agent.velocity
        tx = min(max(px + ACTION_SCALE * dx, lo), hi)
        ty = min(max(py + ACTION_SCALE * dy, lo), hi)
        dt = 1.0 / SIM_HZ
        contacts = 0
        agent, space = self.agent, self.space
        for _ in range(SIM_HZ // CONTROL_HZ):
            # PD control of the kinematic agent; pymunk then moves it by p += v dt.
            vx += (K_P * (tx - px) - K_V * vx) * dt
            vy += (K_P * (ty - py) - K_V * vy) * dt
            agent.velocity = (vx, vy)
            self._touching = False
            space.step(dt)
            px, py = agent.position
            contacts += self._touching
        return contacts
