"""PushObj environment: API, geometry, physics, success criterion and shifts."""
import math

import gymnasium as gym
import numpy as np
import pymunk
import pytest
from gymnasium.utils.env_checker import check_env

import adajepa_mini  # noqa: F401  (registers the gymnasium ids)
from adajepa_mini.envs import SHAPES, PushObjEnv, get_shape, success
from adajepa_mini.envs.pushobj import AGENT_COLOUR, ANCHOR_COLOUR, BLOCK_COLOUR, RED

EXPECTED_AREA = {"T": 6300, "smallT": 6400, "+": 8000, "L": 6400, "Z": 6400, "square": 6400, "I": 6400}


@pytest.mark.parametrize("shape", list(SHAPES))
def test_env_checker_passes(shape):
    env = gym.make("adajepa_mini/PushObj-v0", shape=shape, shift=None, image_size=64)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs["pixels"].shape == (64, 64, 3) and obs["pixels"].dtype == np.uint8
    assert obs["proprio"].dtype == np.float32 and info["state"].shape == (7,)


def test_unknown_names_list_valid_choices():
    with pytest.raises(ValueError, match="valid shapes: T, L, Z"):
        PushObjEnv(shape="hexagon")
    with pytest.raises(ValueError, match="valid shifts: .*blur.*red_agent"):
        PushObjEnv(shift="fog")


@pytest.mark.parametrize("shape", list(SHAPES))
def test_shape_area_inertia_and_footprint(shape):
    s = get_shape(shape)
    assert s.area == EXPECTED_AREA[shape]
    env = PushObjEnv(shape=shape, image_size=512)
    assert sum(p.area for p in env.block_shapes) == pytest.approx(s.area)
    # moment about the true centre of gravity equals pymunk's per-part moments with area-split mass
    cog = s.centroid
    ref = sum(pymunk.moment_for_poly(a / s.area, [tuple(v) for v in poly], offset=tuple(-cog))
              for poly, a in zip(s.polygons, s.areas))
    assert env.block.moment == pytest.approx(ref, rel=1e-6)
    assert tuple(env.block.center_of_gravity) == pytest.approx(tuple(cog))
    # rendered footprint at 1 px per world unit, block away from the agent
    img = env.render_state(np.array([40, 40, 300, 300, 0.3, 0, 0]))
    n_block = int(np.all(img == BLOCK_COLOUR, axis=-1).sum())
    assert n_block == pytest.approx(s.area, rel=0.03)


def test_rotational_symmetry_orders():
    assert {n: SHAPES[n].symmetry for n in SHAPES} == {"T": 1, "L": 1, "Z": 2, "+": 4, "I": 2, "smallT": 1,
                                                        "square": 4}


def test_square_moment_is_textbook():
    assert get_shape("square").moment(1.0) == pytest.approx((80**2 + 80**2) / 12)


def test_success_criterion_on_hand_made_states():
    g = np.array([100, 100, 250, 250, 0.5, 0, 0])
    assert success(g, g)
    assert success(g + [10, 0, 0, 10, 0.3, 5, 5], g)            # 14.1 px, 0.3 rad < pi/9
    assert not success(g + [15, 0, 15, 0, 0, 0, 0], g)          # 21.2 px
    assert not success(g + [0, 0, 0, 0, math.pi / 9 + 0.01, 0, 0], g)
    wrapped = g.copy(); wrapped[4] = 0.5 + 2 * math.pi - 0.1      # angle wraps around
    assert success(wrapped, g)
    batch = np.stack([g, g + [30, 0, 0, 0, 0, 0, 0]])
    assert success(batch, g).tolist() == [True, False]


def test_reset_to_exact_state_and_goal_terminates():
    env = PushObjEnv("T")
    s = np.array([100.0, 120.0, 300.0, 310.0, 1.0, 0.0, 0.0])
    obs, info = env.reset(seed=0, options={"state": s, "goal_state": s})
    np.testing.assert_allclose(info["state"], s, atol=1e-9)
    assert info["is_success"]
    _, _, terminated, _, info = env.step(np.zeros(2))
    assert terminated and info["is_success"]
    far = s.copy(); far[:2] += 100
    env.reset(seed=0, options={"state": s, "goal_state": far})
    _, r, terminated, _, info = env.step(np.zeros(2))
    assert not terminated and not info["is_success"] and r == 0.0


def test_agent_follows_relative_action_and_pushes_block():
    env = PushObjEnv("square")
    s = np.array([100.0, 256.0, 200.0, 256.0, 0.0, 0.0, 0.0])  # block to the right of the agent
    env.reset(seed=0, options={"state": s})
    total = 0
    for _ in range(10):
        _, _, _, _, info = env.step(np.array([0.3, 0.0]))
        total += info["contacts"]
    st = info["state"]
    assert st[0] > 150 and abs(st[1] - 256) < 1          # moved right about 30 px per step
    assert total > 0 and st[2] > 205                        # touched and pushed the block
    env.reset(seed=0, options={"state": s})
    for _ in range(10):
        env.step(np.array([-0.3, 0.0]))                     # moving away never touches it
    assert env.get_state()[2] == pytest.approx(200.0)


def test_block_is_quasi_static():
    env = PushObjEnv("T")
    s = np.array([100.0, 100.0, 300.0, 300.0, 0.2, 0.0, 0.0])
    env.reset(seed=0, options={"state": s})
    env.block.velocity = (500.0, 0.0)
    env.step(np.zeros(2))
    assert env.get_state()[2] < 300.0 + 500.0 * 0.011  # at most one substep of motion: velocity is not kept


def test_same_seed_same_trajectory():
    def run(seed):
        env = PushObjEnv("L", shift="snp1")
        obs, info = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        out = [obs["pixels"]]
        for _ in range(20):
            obs, *_ = env.step(rng.uniform(-1, 1, 2))
            out.append(obs["pixels"])
        return np.stack(out), env.get_state()
    (p1, s1), (p2, s2), (_, s3) = run(3), run(3), run(4)
    assert np.array_equal(p1, p2) and np.array_equal(s1, s2)
    assert not np.array_equal(s1, s3)


# --------------------------------------------------------------------------------------- shifts
STATE = np.array([380.0, 120.0, 150.0, 380.0, 0.7, 0.0, 0.0])


def _frame(shift, level=None, size=64, seed=0):
    env = PushObjEnv("T", shift=shift, shift_level=level, image_size=size)
    obs, _ = env.reset(seed=seed, options={"state": STATE})
    return obs["pixels"]


def _high_freq(img):
    """Spectral energy above half the Nyquist frequency."""
    x = img.astype(np.float64).mean(-1)
    f = np.abs(np.fft.fftshift(np.fft.fft2(x - x.mean()))) ** 2
    n = x.shape[0]
    u = np.abs(np.arange(n) - n // 2)
    high = (u[:, None] > n // 4) | (u[None, :] > n // 4)
    return f[high].sum()


def test_blur_lowers_high_frequency_energy():
    clean = _frame(None)
    assert _high_freq(_frame("blur")) < 0.8 * _high_freq(clean)
    assert _high_freq(_frame("blur", 6.0)) < _high_freq(_frame("blur", 2.0))


@pytest.mark.parametrize("shift,density", [("snp1", 0.01), ("snp5", 0.05)])
def test_salt_and_pepper_sets_extreme_pixels(shift, density):
    clean, noisy = _frame(None, size=128), _frame(shift, size=128)
    changed = np.any(clean != noisy, axis=-1)
    assert np.all(np.isin(noisy[changed], [0, 255]))
    black = np.all(noisy == 0, axis=-1).mean()          # the clean frame has no black pixels
    assert 0.6 * density < black < 1.4 * density
    assert changed.mean() > 0.6 * density
    assert not np.array_equal(noisy, _frame(shift, size=128, seed=1))  # fresh noise from the seeded RNG


def test_dark_lowers_brightness():
    clean, dark = _frame(None), _frame("dark")
    assert dark.mean() == pytest.approx(0.5 * clean.mean(), rel=0.02)
    assert _frame("dark", 0.2).mean() < dark.mean()


@pytest.mark.parametrize("shift,obj", [("red_block", "block"), ("red_anchor", "anchor"), ("red_agent", "agent")])
def test_colour_shifts_turn_the_right_object_red(shift, obj):
    clean, shifted = _frame(None, size=128), _frame(shift, size=128)
    colour = {"block": BLOCK_COLOUR, "anchor": ANCHOR_COLOUR, "agent": AGENT_COLOUR}
    for name, c in colour.items():
        mask = np.all(clean == c, axis=-1)
        assert mask.sum() > 20
        is_red = np.all(shifted[mask] == RED, axis=-1).mean()
        assert is_red == (1.0 if name == obj else 0.0)


@pytest.mark.parametrize("shift", ["blur", "snp5", "dark", "red_block"])
def test_shifts_leave_the_state_untouched(shift):
    def states(sh):
        env = PushObjEnv("T", shift=sh)
        env.reset(seed=0, options={"state": np.array([200.0, 250.0, 260.0, 250.0, 0.0, 0, 0])})
        return np.stack([env.step(np.array([0.3, 0.05]))[4]["state"] for _ in range(15)])
    np.testing.assert_array_equal(states(None), states(shift))


def test_bad_shift_level_is_refused():
    with pytest.raises(ValueError, match="shift_level"):
        PushObjEnv(shift="snp1", shift_level=float("nan"))


@pytest.mark.parametrize("shift,level", [("dark", 0.3), ("red_anchor", None), ("snp5", None), ("blur", 4.0)])
def test_set_shift_switches_the_camera_like_an_env_built_with_it(shift, level):
    """``set_shift`` on a clean env renders as an env built with the shift (same RNG stream), and back."""
    env = PushObjEnv("T", image_size=64)
    env.reset(seed=0, options={"state": STATE})
    env.set_shift(shift, level)
    built = PushObjEnv("T", shift=shift, shift_level=level, image_size=64)
    built.reset(seed=0, options={"state": STATE})
    env.np_random, built.np_random = np.random.default_rng(7), np.random.default_rng(7)
    assert np.array_equal(env.render_state(STATE), built.render_state(STATE))
    env.set_shift(None)
    assert np.array_equal(env.render_state(STATE), env.render_state(STATE, clean=True))


def test_set_shift_refuses_bad_values_and_changes_nothing():
    env = PushObjEnv("T", shift="dark")
    for args, match in ((("fog",), "valid shifts"), (("dark", 2.0), r"shift_level for 'dark' .*\[0, 1\]"),
                        (("red_block", 0.5), "needs a pixel shift")):
        with pytest.raises(ValueError, match=match):
            env.set_shift(*args)
        assert (env.shift, env.shift_level) == ("dark", 0.5)
