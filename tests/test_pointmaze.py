"""PointMaze environment: API, reference physics, dynamics shifts, rendering, success and input checks."""
import math
import os
import tempfile
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import adajepa_mini  # noqa: F401  (registers the gymnasium ids)
from adajepa_mini.envs import ENV_IDS, IMAGE_SIZE_RANGE
from adajepa_mini.envs.layouts import MEDIUM_MAZE, cell_to_xy, open_cells
from adajepa_mini.envs.pointmaze import (BALL_COLOUR, BALL_DRAW_RADIUS, BALL_MASS, DAMPING_SCALE_RANGE, FLOOR_COLOUR,
                                         FRAME_SKIP, GEAR, JOINT_DAMPING, MASS_SCALE_RANGE, MAX_SPEED, TIMESTEP,
                                         VELOCITY_CLIP, WALL_COLOUR, PointMazeEnv, success)

NAN, INF = float("nan"), float("inf")
OPEN_ROOM = [[1] * 12] + [[1] + [0] * 10 + [1] for _ in range(10)] + [[1] * 12]   # 10 x 10 free cells
CORNER = np.array([-2.5, -2.5, 0.0, 0.0])                                           # medium maze cell (6, 1)


def _make(entry, **kwargs):
    return gym.make(ENV_IDS["pointmaze"], **kwargs) if entry == "gym.make" else PointMazeEnv(**kwargs)


@pytest.mark.parametrize("maze", ["medium", OPEN_ROOM])
def test_env_checker_passes(maze):
    env = gym.make(ENV_IDS["pointmaze"], maze=maze)
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    assert obs["pixels"].shape == (64, 64, 3) and obs["pixels"].dtype == np.uint8
    assert obs["proprio"].dtype == np.float32 and info["state"].shape == (4,)
    np.testing.assert_allclose(obs["proprio"], info["state"], rtol=1e-6)


def test_model_has_the_reference_settings():
    env = PointMazeEnv()
    m = env.model
    assert m.opt.timestep == TIMESTEP == 0.01 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert np.all(m.opt.gravity == 0) and m.opt.iterations == 20
    np.testing.assert_array_equal(m.dof_damping, [JOINT_DAMPING, JOINT_DAMPING])
    assert BALL_MASS == pytest.approx(1000 * 4 / 3 * math.pi * 0.1**3)
    assert m.body_mass[env.model.body("ball").id] == pytest.approx(BALL_MASS, rel=1e-12)
    np.testing.assert_array_equal(m.actuator_gear[:, 0], [GEAR, GEAR])
    np.testing.assert_array_equal(m.actuator_ctrlrange, [[-1, 1], [-1, 1]])
    assert m.ngeom == 1 + sum(map(sum, MEDIUM_MAZE))                  # the ball and one box per wall cell
    env.reset(seed=0, options={"state": CORNER})
    env.step(np.zeros(2))
    assert env.data.time == pytest.approx(FRAME_SKIP * TIMESTEP)


def test_trajectory_matches_gymnasium_robotics_point_maze(monkeypatch, tmp_path):
    """The same controls on gymnasium-robotics' own model (its temporary MJCF goes to tmp_path) give the
    same trajectory, wall contacts included."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import gymnasium_robotics
        gym.register_envs(gymnasium_robotics)
        ref = gym.make("PointMaze_Medium-v3", continuing_task=False).unwrapped.point_env
    rm, rd = ref.model, ref.data
    rd.qpos[:], rd.qvel[:] = CORNER[:2], 0.0
    env = PointMazeEnv()
    env.reset(seed=0, options={"state": CORNER})
    rng = np.random.default_rng(0)
    contacts = 0
    for t in range(300):
        if t % 10 == 0:
            a = rng.uniform(-1, 1, 2)
        contacts += env.simulate(a)
        rd.ctrl[:] = a
        rd.qvel[:] = np.clip(rd.qvel, -VELOCITY_CLIP, VELOCITY_CLIP)   # what PointEnv.step does before stepping
        mujoco.mj_step(rm, rd, nstep=FRAME_SKIP)
        np.testing.assert_allclose(env.get_state(), np.concatenate([rd.qpos, rd.qvel]), atol=1e-9)
    assert contacts > 50   # the ball hit walls along the way


def test_no_temporary_files(monkeypatch, tmp_path):
    (tmp_path / "tmp").mkdir()
    (tmp_path / "cwd").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    monkeypatch.chdir(tmp_path / "cwd")
    env = PointMazeEnv(maze=OPEN_ROOM)
    env.reset(seed=0)
    env.step(np.ones(2))
    gym.make(ENV_IDS["pointmaze"]).reset(seed=0)
    assert os.listdir(tmp_path / "tmp") == [] and os.listdir(tmp_path / "cwd") == []


# ------------------------------------------------------------------------------- dynamics shifts
def _free_run(actions, mass_scale=1.0, damping_scale=1.0):
    """Positions and velocities along x in the open room under constant-y-free actions."""
    env = PointMazeEnv(maze=OPEN_ROOM, mass_scale=mass_scale, damping_scale=damping_scale)
    env.reset(seed=0, options={"state": np.array([-4.0, 0.0, 0.0, 0.0])})
    return np.array([env.step(np.array([a, 0.0]))[4]["state"][[0, 2]] for a in actions])


def _euler(actions, mass, damping):
    """MuJoCo's Euler step for one free slide joint (damping implicit): v <- (m v + h F) / (m + h c),
    x <- x + h v, with the velocity clipped to +-5 before each env step."""
    x, v, h, out = -4.0, 0.0, TIMESTEP, []
    for a in actions:
        v = min(max(v, -VELOCITY_CLIP), VELOCITY_CLIP)
        for _ in range(FRAME_SKIP):
            v = (mass * v + h * GEAR * a) / (mass + h * damping)
            x += h * v
        out.append((x, v))
    return np.array(out)


@pytest.mark.parametrize("mass_scale,damping_scale", [(1.0, 1.0), (0.2, 1.0), (1.0, 20.0), (0.2, 20.0), (3.0, 0.0)])
def test_free_motion_follows_newton_with_the_scaled_mass_and_damping(mass_scale, damping_scale):
    actions = [1.0] * 8 + [-0.5] * 4 + [0.0] * 4
    np.testing.assert_allclose(_free_run(actions, mass_scale, damping_scale),
                               _euler(actions, BALL_MASS * mass_scale, JOINT_DAMPING * damping_scale), atol=1e-9)


def test_shifts_move_the_ball_as_physics_says():
    push = [0.5] * 6
    default, light, damped = _free_run(push), _free_run(push, mass_scale=0.2), _free_run(push, damping_scale=20)
    # from rest, before the velocity clip: a = F / m, so the first step's displacement scales as 1 / mass
    assert light[0, 0] + 4 == pytest.approx(5 * (default[0, 0] + 4), rel=0.05)
    assert light[-1, 0] > default[-1, 0] > damped[-1, 0]
    # high damping: speed approaches F / c = 50 / 20 = 2.5, far below the clip the others reach
    assert damped[-1, 1] < 2.5 < default[-1, 1]


def test_set_dynamics_changes_the_mass_matrix():
    env = PointMazeEnv()
    env.set_dynamics(mass_scale=0.2, damping_scale=20.0)
    mujoco.mj_forward(env.model, env.data)
    full = np.zeros((2, 2))
    mujoco.mj_fullM(env.model, env.data, full)
    np.testing.assert_allclose(np.diag(full), 0.2 * BALL_MASS, rtol=1e-12)
    np.testing.assert_allclose(env.model.dof_damping, 20.0 * JOINT_DAMPING)
    env.set_dynamics()
    mujoco.mj_forward(env.model, env.data)
    mujoco.mj_fullM(env.model, env.data, full)
    np.testing.assert_allclose(np.diag(full), BALL_MASS, rtol=1e-12)


def test_walls_stop_the_ball():
    env = PointMazeEnv()
    env.reset(seed=0, options={"state": CORNER})           # cell (6, 1): walls left and below
    contacts = sum(env.step(np.array([-1.0, -1.0]))[4]["contacts"] for _ in range(20))
    x, y = env.get_state()[:2]
    assert contacts > 0 and x > -3.0 and y > -3.0          # the wall faces are at -3; the ball's radius 0.1


# ------------------------------------------------------------------------------------- rendering
def _ball_centre(img, env):
    """Coverage-weighted centroid (pixels) and area of the ball, from how far each pixel's green channel
    (where the ball differs from floor and walls) moved toward the ball's."""
    bg = env.background[..., 1].astype(np.float64)
    cover = (img[..., 1] - bg) / (BALL_COLOUR[1] - bg)
    vv, uu = np.mgrid[:img.shape[0], :img.shape[1]] + 0.5
    return (cover * uu).sum() / cover.sum(), (cover * vv).sum() / cover.sum(), cover.sum()


@pytest.mark.parametrize("size", [64, 128])
def test_walls_and_ball_are_drawn_where_the_state_says(size):
    env = PointMazeEnv(image_size=size)
    px = size / 8
    img = env.render_state(np.array([0.0, 0.0, 0.0, 0.0]))
    for r, row in enumerate(MEDIUM_MAZE):
        for c, wall in enumerate(row):
            centre = img[int((r + 0.5) * px), int((c + 0.5) * px)]
            if (r, c) != (3, 4):   # the ball sits at the corner of cells (3, 3), (3, 4), (4, 3), (4, 4)
                assert tuple(centre) == (WALL_COLOUR if wall else FLOOR_COLOUR)
    rng = np.random.default_rng(0)
    for r, c in open_cells(MEDIUM_MAZE)[::3]:
        x, y = cell_to_xy(MEDIUM_MAZE, r, c) + rng.uniform(-0.25, 0.25, 2)
        u, v, area = _ball_centre(env.render_state(np.array([x, y, 0.0, 0.0])), env)
        assert u == pytest.approx((x + 4) * px, abs=0.05) and v == pytest.approx((4 - y) * px, abs=0.05)
        assert area == pytest.approx(math.pi * (BALL_DRAW_RADIUS * px) ** 2, rel=0.05)


def test_rendering_is_deterministic_and_shows_no_goal():
    def frames(goal):
        env = PointMazeEnv()
        env.reset(seed=3, options={"goal_state": goal})
        return np.stack([env.step(np.array([0.7, -0.2]))[0]["pixels"] for _ in range(10)])
    a, b = frames(np.array([2.5, 2.5, 0, 0])), frames(np.array([-2.5, 2.5, 0, 0]))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, frames(np.array([2.5, 2.5, 0, 0])))
    assert not np.array_equal(a[0], a[-1])                 # the ball moved in the picture
    env = PointMazeEnv(render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(env.render(), obs["pixels"])


def test_same_seed_same_trajectory():
    def run(seed):
        env = PointMazeEnv(mass_scale=0.5)
        _, info = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        return np.stack([info["state"]] + [env.step(rng.uniform(-1, 1, 2))[4]["state"] for _ in range(30)])
    np.testing.assert_array_equal(run(2), run(2))
    assert not np.array_equal(run(2), run(5))


def test_random_resets_are_in_open_cells_at_rest():
    env = PointMazeEnv()
    centres = np.array([cell_to_xy(MEDIUM_MAZE, r, c) for r, c in open_cells(MEDIUM_MAZE)])
    for seed in range(30):
        s = env.reset(seed=seed)[1]["state"]
        assert np.abs(centres - s[:2]).max(1).min() <= 0.25 and np.all(s[2:] == 0)


def test_speed_stays_inside_the_observation_bound():
    env = PointMazeEnv(mass_scale=MASS_SCALE_RANGE[0], damping_scale=0.0)
    env.reset(seed=0, options={"state": CORNER})
    rng = np.random.default_rng(0)
    speeds = [np.abs(env.step(np.sign(rng.uniform(-1, 1, 2)))[4]["state"][2:]).max() for _ in range(300)]
    assert VELOCITY_CLIP < max(speeds) <= MAX_SPEED
    one_push = VELOCITY_CLIP + FRAME_SKIP * TIMESTEP * GEAR / (BALL_MASS * MASS_SCALE_RANGE[0])
    assert max(speeds) < 1.1 * one_push < MAX_SPEED


# --------------------------------------------------------------------------------------- success
def test_success_criterion_and_termination():
    g = np.array([1.0, 2.0, 0.0, 0.0])
    assert success(g + [0.3, 0.3, 4, 4], g) and not success(g + [0.4, 0.4, 0, 0], g)   # 0.42 < 0.5 < 0.57
    assert success(np.stack([g, g + [0.6, 0, 0, 0]]), g).tolist() == [True, False]
    env = PointMazeEnv()
    env.reset(seed=0, options={"state": CORNER, "goal_state": CORNER + [0.2, 0.0, 0, 0]})
    _, r, terminated, _, info = env.step(np.zeros(2))
    assert terminated and info["is_success"] and r == 1.0
    env.reset(seed=0, options={"state": CORNER, "goal_state": np.array([2.5, 2.5, 0, 0])})
    _, r, terminated, _, info = env.step(np.zeros(2))
    assert not terminated and not info["is_success"] and r == 0.0
    _, info = env.reset(seed=0, options={"state": CORNER})
    assert "is_success" not in info and env.goal_state is None


# ---------------------------------------------------------------------------------- input checks
BAD_KWARGS = [
    ({"maze": "large"}, r"unknown maze 'large'; valid: 'medium' or a layout"),
    ({"maze": [[1, 1, 1], [1, 0]]}, "equal-length rows"),
    ({"maze": [[1, 1, 1], [1, 2, 1], [1, 1, 1]]}, "values other than 0 and 1: \\[2\\]"),
    ({"maze": [[1, 1, 1], [1, 0, 0], [1, 1, 1]]}, "wall border"),
    ({"maze": [[1, 1, 1], [1, 1, 1], [1, 1, 1]]}, "at least one open cell"),
    ({"maze": [[1, 1], [1, 1]]}, r"3 to 32 rows and columns, got 2 x 2"),
    ({"maze": [[1] * 40] * 3}, r"3 to 32 rows and columns, got 3 x 40"),
    ({"maze": [["#", "#"]]}, "equal-length rows"),
    ({"maze": None}, "layout"),
    ({"mass_scale": 0.0}, r"mass_scale must be a finite number in \[0.1, 10\], got 0.0"),
    ({"mass_scale": NAN}, r"mass_scale must be a finite number in \[0.1, 10\], got nan"),
    ({"mass_scale": "0.2"}, r"mass_scale must be a finite number"),
    ({"mass_scale": True}, r"mass_scale must be a finite number"),
    ({"damping_scale": -1.0}, r"damping_scale must be a finite number in \[0, 100\], got -1.0"),
    ({"damping_scale": INF}, r"damping_scale must be a finite number in \[0, 100\], got inf"),
    ({"image_size": 4}, r"image_size must be an integer in \[8, 1024\], got 4"),
    ({"render_mode": "video"}, "valid: None, 'rgb_array'"),
]


@pytest.mark.filterwarnings("ignore:.*render_mode")   # gym.make warns before the env refuses
@pytest.mark.parametrize("entry", ["PointMazeEnv", "gym.make"])
@pytest.mark.parametrize("kwargs,match", BAD_KWARGS, ids=[str(k)[:40] for k, _ in BAD_KWARGS])
def test_bad_kwargs_are_refused(entry, kwargs, match):
    with pytest.raises(ValueError, match=match):
        _make(entry, **kwargs)


@pytest.mark.parametrize("name,rng", [("mass_scale", MASS_SCALE_RANGE), ("damping_scale", DAMPING_SCALE_RANGE),
                                      ("image_size", IMAGE_SIZE_RANGE)])
def test_range_ends_are_accepted(name, rng):
    for value in rng:
        obs, _ = PointMazeEnv(**{name: value}).reset(seed=0)
        assert np.all(np.isfinite(obs["proprio"]))


def test_set_dynamics_refuses_bad_values_and_keeps_the_old_ones():
    env = PointMazeEnv(mass_scale=0.2)
    with pytest.raises(ValueError, match=r"damping_scale must be a finite number in \[0, 100\]"):
        env.set_dynamics(mass_scale=1.0, damping_scale=1e3)
    assert env.mass_scale == 0.2 and env.model.body_mass[-1] == pytest.approx(0.2 * BALL_MASS)


BAD_ACTIONS = [([NAN, 0.0], "finite"), ([0.0, INF], "finite"), ([NAN], "2 numbers"), ([0.1, 0.2, 0.3], "2 numbers"),
               ("left", "2 finite numbers")]


@pytest.mark.parametrize("entry", ["step", "simulate", "gym.make step"])
@pytest.mark.parametrize("action,match", BAD_ACTIONS, ids=[repr(a) for a, _ in BAD_ACTIONS])
def test_bad_actions_are_refused_and_do_not_poison_the_state(entry, action, match):
    env = _make("gym.make" if entry.startswith("gym") else "class")
    env.reset(seed=0, options={"state": CORNER})
    sim = env.unwrapped
    before = sim.get_state()
    with pytest.raises(ValueError, match=rf"action must be {match} \(fx, fy in \[-1, 1\]"):
        sim.simulate(action) if entry == "simulate" else env.step(action)
    np.testing.assert_array_equal(sim.get_state(), before)
    _, _, _, _, info = env.step(np.array([1.0, 0.0], np.float32))
    assert np.all(np.isfinite(info["state"])) and info["state"][0] > before[0]


def test_out_of_range_actions_are_clipped():
    def end(action):
        env = PointMazeEnv()
        env.reset(seed=0, options={"state": CORNER})
        return env.step(np.asarray(action))[4]["state"]
    np.testing.assert_array_equal(end([7.0, -1e30]), end([1.0, -1.0]))


BAD_STATES = [
    (CORNER + [NAN, 0, 0, 0], r"x must be a finite number in \[-4, 4\], got nan"),
    (CORNER + [0, 0, INF, 0], r"vx must be a finite number"),
    (np.array([9.0, 0.0, 0, 0]), r"x must be a finite number in \[-4, 4\], got 9.0"),
    (np.array([0.0, 0.0, 0, 2 * MAX_SPEED]), r"vy must be a finite number in \[-30, 30\]"),
    (np.array([-3.5, -3.5, 0, 0]), r"position \(-3.5, -3.5\) is inside a wall \(cell row 7, col 0\)"),
    (np.array([0.5, 2.5, 0, 0]), r"inside a wall \(cell row 1, col 4\)"),
    (CORNER[:3], r"must have shape \(4,\)"),
    ("abc", "must be 4 numbers"),
]


@pytest.mark.parametrize("entry,key", [("class", "state"), ("class", "goal_state"), ("gym.make", "state"),
                                       ("set_state", "state")])
@pytest.mark.parametrize("state,match", BAD_STATES, ids=[m.split(" ")[0] for _, m in BAD_STATES])
def test_bad_states_are_refused_before_anything_changes(entry, key, state, match):
    env = _make("class" if entry == "set_state" else entry)
    env.reset(seed=0, options={"state": CORNER, "goal_state": CORNER})
    sim = env.unwrapped
    before = sim.get_state()
    with pytest.raises(ValueError, match=match):
        sim.set_state(state) if entry == "set_state" else env.reset(seed=1, options={key: state})
    np.testing.assert_array_equal(sim.get_state(), before)
    np.testing.assert_array_equal(sim.goal_state, CORNER)


def test_a_ball_pressed_slightly_into_a_wall_is_accepted():
    env = PointMazeEnv()
    env.reset(seed=0, options={"state": np.array([-3.05, -2.5, 0, 0])})   # 0.05 into the left wall
    with pytest.raises(ValueError, match="inside a wall"):
        env.reset(seed=0, options={"state": np.array([-3.15, -2.5, 0, 0])})


def test_maze_shift_demo_replays_the_same_actions_under_each_shift():
    """The notebook's demo: one start and one action sequence for every setting; the default run is
    what the env gives for those actions, and heavy damping covers less ground than the default."""
    from adajepa_mini.inspection import maze_shift_demo
    demo = maze_shift_demo({"default": (1.0, 1.0), "damping 50": (1.0, 50.0)}, steps=30, seed=3)
    default, damped = demo["states"]["default"], demo["states"]["damping 50"]
    assert default.shape == damped.shape == (31, 4) and demo["actions"].shape == (30, 2)
    assert np.array_equal(default[0], damped[0]) and not default[0, 2:].any()
    env = PointMazeEnv(maze=demo["layout"])
    env.reset(options={"state": default[0]})
    replay = np.array([env.step(a)[4]["state"] for a in demo["actions"]])
    assert np.array_equal(replay, default[1:])  # the env is deterministic: exactly the same states
    path = lambda s: np.linalg.norm(np.diff(s[:, :2], axis=0), axis=1).sum()  # noqa: E731
    assert path(damped) < 0.5 * path(default)
