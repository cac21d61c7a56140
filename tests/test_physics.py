"""PushObj physics options (issue 17 item 5): pusher-block friction and the block's inertia change the dynamics
as the contact mechanics predicts, and every env built for a checkpoint gets the physics of its training data
(a record without friction means the old friction 1)."""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pymunk
import pytest

import adajepa_mini  # noqa: F401  (registers the gymnasium ids)
from adajepa_mini.checkpoint import save_checkpoint, trained_physics
from adajepa_mini.data import CollectConfig, collect, load_dataset, record_exploration
from adajepa_mini.dataset_files import recorded_env_settings
from adajepa_mini.envs import ENV_IDS, PHYSICS_DEFAULTS, SHAPES, UNRECORDED_PHYSICS, PushObjEnv, recorded_physics
from adajepa_mini.envs.pushobj import SIM_HZ, UNRECORDED_CONTACT_FRICTION
from adajepa_mini.evaluation import EvalConfig, evaluate, make_problems
from adajepa_mini.mpc import MPCConfig
from adajepa_mini.oracle import simulator
from adajepa_mini.shipped import ShippedBundle, episode_physics

EXACT = 1e-9
"""relative tolerance of relations pymunk's solver satisfies exactly (a handful of double-precision operations
each, so errors are ~1e-15; 1e-9 leaves six orders of margin and still fails on any real violation)"""
SQUARE_AT_REST = [226.0, 202.0, 256.0, 256.0, 0.0, 0.0, 0.0]
"""the pusher 1 px into the top edge (y = 216) of a square block centred at (256, 256), 30 px left of its centre"""


def pusher_block_arbiters(env: PushObjEnv) -> list[pymunk.Arbiter]:
    out: list[pymunk.Arbiter] = []
    env.block.each_arbiter(lambda arb: out.append(arb) if any(s.body is env.agent for s in arb.shapes) else None)
    return out


# ---------------------------------------------------------------------------------- mass distribution
def test_the_two_inertia_models_set_the_documented_centre_of_gravity_and_moment():
    true, lineage = PushObjEnv("T"), PushObjEnv("T", inertia="lineage")
    assert true.block.moment == pytest.approx(SHAPES["T"].moment(1.0), rel=EXACT)
    assert tuple(true.block.center_of_gravity) == pytest.approx((0.0, (3600 * 15 + 2700 * 75) / 6300), abs=EXACT)
    assert lineage.block.moment == pytest.approx(3000.0, rel=EXACT)  # the lineage's value for T (issue 17)
    assert tuple(lineage.block.center_of_gravity) == pytest.approx((0.0, 45.0), abs=EXACT)
    for name, shape in SHAPES.items():  # the lineage's rule, computed with pymunk as its add_tee does
        parts = [pymunk.Poly(None, [tuple(p) for p in poly]) for poly in shape.polygons]
        ref_moment = len(parts) * pymunk.moment_for_poly(1.0, [tuple(p) for p in shape.polygons[0]])
        ref_cog = np.mean([tuple(p.center_of_gravity) for p in parts], axis=0)
        env = PushObjEnv(name, inertia="lineage")
        assert env.block.moment == pytest.approx(ref_moment, rel=EXACT), name
        assert np.allclose(tuple(env.block.center_of_gravity), ref_cog, atol=EXACT), name


def test_physics_options_go_through_gym_make():
    env = gym.make(ENV_IDS["pushobj"], shape="+", contact_friction=0.7, inertia="lineage").unwrapped
    assert env.physics == {"contact_friction": 0.7, "inertia": "lineage"}
    assert PushObjEnv().physics == PHYSICS_DEFAULTS == {"contact_friction": 0.0, "inertia": "true"}


# ---------------------------------------------------------------------------------------- friction
@pytest.mark.parametrize("mu", [0.0, 0.5, 1.0])
def test_the_contact_impulse_of_a_sliding_push_obeys_coulomb_with_contact_friction(mu):
    """A pusher sliding fast along the top edge while pressing into it: each step's pusher-block impulse J has
    |tangential| / |normal| = mu (sliding Coulomb friction: the coefficient is contact_friction, not the product
    with another shape's friction), and the contact normal is the block's edge normal, turned with the block."""
    env = PushObjEnv("square", contact_friction=mu)
    env.reset(seed=0, options={"state": SQUARE_AT_REST})
    seen = 0
    for _ in range(5):  # the pusher stays over the flat edge (its centre ends 27 px right of the block's)
        env.simulate([0.3, 0.06])
        for arb in pusher_block_arbiters(env):
            j, n = arb.total_impulse, arb.normal
            assert abs(j.cross(n)) == pytest.approx(mu * abs(j.dot(n)), rel=EXACT, abs=EXACT * j.length)
            edge_normal = pymunk.Vec2d(0.0, -1.0).rotated(env.block.angle)
            assert abs(n.dot(edge_normal)) == pytest.approx(1.0, abs=EXACT)
            seen += 1
    assert seen == 5


def test_a_push_sliding_along_an_edge_drags_the_block_only_with_friction():
    """The pusher moves at a constant velocity along the top edge of a square, pressing into it; the square's
    velocity is zero at the start of each substep (damping 0), so each substep moves its centre along the
    contact impulse. Frictionless, that is the edge normal (0, 1) turned by the block's angle: every substep's
    displacement is normal to the edge (up to rounding), so the drag along the edge is bounded by the turn:
    |sum dx| <= sum |dy| tan(max |angle|). With friction 1 the impulse leans 45 degrees into the slide and
    the block is dragged along with it, far past that bound."""
    drag = {}
    for mu in (0.0, 1.0):
        env = PushObjEnv("square", contact_friction=mu)
        env.reset(seed=0, options={"state": SQUARE_AT_REST})
        env.agent.velocity = (110.0, 22.0)  # 55 px in 0.5 s: the pusher stays over the 80 px edge
        xy, angles = [np.array(env.block.position)], []
        for _ in range(SIM_HZ // 2):
            angles.append(env.block.angle)
            env.space.step(1.0 / SIM_HZ)
            xy.append(np.array(env.block.position))
        d, a = np.diff(np.array(xy), axis=0), np.array(angles)
        tangent = np.abs(d[:, 0] * np.cos(a) + d[:, 1] * np.sin(a))   # along the edge, (cos a, sin a)
        lengths = np.linalg.norm(d, axis=1)
        bound = np.abs(d[:, 1]).sum() * math.tan(np.abs(a).max())
        drag[mu] = (d[:, 0].sum(), bound, tangent, lengths)
    dx0, bound0, tangent0, len0 = drag[0.0]
    assert (tangent0 <= EXACT * np.maximum(len0, 1.0)).all()
    assert abs(dx0) <= bound0 + EXACT
    dx1, bound1, tangent1, len1 = drag[1.0]
    assert (tangent1[len1 > 0] / len1[len1 > 0]).max() > 0.5       # sin 45 deg = 0.71 while sliding
    assert dx1 > 3 * bound1 and dx1 > 3 * abs(dx0)                   # dragged along the slide


# ----------------------------------------------------------------------------------------- inertia
def test_lineage_inertia_turns_the_plus_less_by_the_ratio_the_impulse_predicts():
    """One frictionless contact on the + (both models put its centre of gravity at the centre): the impulse j
    along the normal n at lever arm d = r x n gives the block an angular speed j d / I and its contact point
    the normal speed j (1/m + d^2 / I); the solver sets the latter to what the pusher demands, the same in both
    models, so the turn the first contact gives is proportional to d / (I + m d^2): true / lineage =
    (I_L + d^2) / (I_T + d^2), 1.78 here (lineage 4000 vs true 1546.7, d = 40 px). pymunk moves bodies before
    it solves contacts, so that turn is the angle after the second substep."""
    turns, moments = {}, {}
    for inertia in ("true", "lineage"):
        env = PushObjEnv("+", inertia=inertia)
        # the pusher 1 px into the exposed top face of the bar (y = -20, x in 20..60), 40 px right of centre
        env.reset(seed=0, options={"state": [296.0, 256.0 - 20 - 15 + 1, 256.0, 256.0, 0.0, 0.0, 60.0]})
        for _ in range(2):
            env.space.step(1.0 / SIM_HZ)
        turns[inertia], moments[inertia] = env.block.angle, env.block.moment
    d2 = 40.0 ** 2
    expected = (moments["lineage"] + d2) / (moments["true"] + d2)
    assert turns["true"] > 0 and turns["lineage"] > 0
    assert turns["true"] / turns["lineage"] == pytest.approx(expected, rel=1e-6)
    assert expected == pytest.approx(5600 / (4640 / 3 + 1600), rel=EXACT)


# ------------------------------------------------------------------------------------- provenance
def test_a_record_without_physics_means_friction_1_and_new_data_records_its_physics(tmp_path, tiny_world):
    assert recorded_physics({}) == recorded_physics(None) == UNRECORDED_PHYSICS
    assert UNRECORDED_PHYSICS == {"contact_friction": UNRECORDED_CONTACT_FRICTION, "inertia": "true"} \
        and UNRECORDED_CONTACT_FRICTION == 1.0
    ds, _ = tiny_world(tmp_path / "new", trajectories=6, steps=20)
    assert recorded_physics(ds.meta["env_config"]) == {"contact_friction": 0.0, "inertia": "true"}
    assert ds.meta["config"]["contact_friction"] == 0.0
    collect(CollectConfig(out=str(tmp_path / "old"), trajectories=6, steps=20, seed=1, test_fraction=0.3,
                          contact_friction=1.0, inertia="lineage"), progress=False)
    old = load_dataset(tmp_path / "old")
    assert recorded_physics(old.meta["env_config"]) == {"contact_friction": 1.0, "inertia": "lineage"}
    assert not np.array_equal(old["train"].states, ds["train"].states)  # same seed, other physics
    with pytest.raises(ValueError, match=r"checkpoint dataset record: contact_friction must be .* got -1"):
        trained_physics({"dataset": {"contact_friction": -1}})


def test_every_env_built_for_a_checkpoint_gets_the_physics_of_its_training_data(tmp_path, tiny_world):
    """A checkpoint whose dataset record has no friction entry (as every shipped one) is evaluated at friction 1;
    one trained on new data at the 0 it records; the oracle's planning simulator and the viewer copy it."""
    from viewer.bundle import load_bundle
    from viewer.episode import EpisodeRunner
    from viewer.spec import RunSpec

    ds, model = tiny_world(tmp_path, trajectories=12, steps=40)
    data = str(tmp_path / "data")
    save_checkpoint(tmp_path / "old.pt", model, dataset={"path": data, "image_size": 64, "shapes": ["T"]})
    save_checkpoint(tmp_path / "new.pt", model, dataset={"path": data, **ds.meta["env_config"]})
    mpc = MPCConfig(max_steps=1)
    mpc.cem.samples, mpc.cem.topk, mpc.cem.iterations = 8, 2, 1
    for name, friction in (("old", 1.0), ("new", 0.0)):
        cfg = EvalConfig(checkpoint=str(tmp_path / f"{name}.pt"), data=data, episodes=2, seeds=(0,), mpc=mpc)
        problems = make_problems(cfg.validate(), data)
        assert {p.env.contact_friction for p in problems} == {friction}
        circle, = problems[0].env.agent.shapes
        assert circle.friction == friction                           # what pymunk simulates with
        assert simulator(problems[0]).physics == problems[0].env.physics
        result = evaluate(cfg, progress=False)
        assert result["config"]["physics"] == {"contact_friction": friction, "inertia": "true"}
        runner = EpisodeRunner({"pushobj": load_bundle(tmp_path / f"{name}.pt", data)})
        assert runner.problem(RunSpec()).env.contact_friction == friction
    oracle = EvalConfig(data=str(tmp_path / "data"), episodes=1, seeds=(0,), mpc=MPCConfig(planner="oracle"))
    assert {p.env.contact_friction for p in make_problems(oracle.validate(), data)} == {0.0}  # the data's


@pytest.mark.parametrize("name", ["pusht", "pushobj"])
def test_the_shipped_checkpoints_plan_in_the_frictionless_physics_they_were_trained_in(name):
    bundle = ShippedBundle(name)
    if not bundle.exists():
        pytest.skip(f"{name} is not shipped")
    assert episode_physics(bundle.checkpoint) == {"contact_friction": 0.0, "inertia": "true"}
    assert recorded_physics(recorded_env_settings(bundle.goals)) == {"contact_friction": 0.0, "inertia": "true"}


def test_fresh_exploration_for_the_diagnostic_uses_the_given_physics():
    runs = {mu: record_exploration("square", 2, 20, seed=3, physics={"contact_friction": mu}) for mu in (0.0, 1.0)}
    assert np.array_equal(runs[0.0].actions[:, 0], runs[1.0].actions[:, 0])   # the same draws ...
    assert not np.array_equal(runs[0.0].states, runs[1.0].states)             # ... in other physics
