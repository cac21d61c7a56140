"""PointMaze exploration roll-outs: array layout, determinism, replay, smoothness, balance and checks."""
import numpy as np
import pytest

from adajepa_mini.envs.layouts import MEDIUM_MAZE, diverse_layouts, xy_to_cell
from adajepa_mini.envs.pointmaze import PointMazeEnv
from adajepa_mini.maze_exploration import MazeExplorationPolicy, MazePolicyConfig, collect_maze_rollouts


@pytest.fixture(scope="module")
def rollouts():
    return collect_maze_rollouts(diverse_layouts()[0][:3], trajectories=6, steps=40, seed=3, progress=False)


def test_arrays_have_the_dataset_layout(rollouts):
    r = rollouts
    assert r["states"].shape == (6, 41, 4) and r["states"].dtype == np.float64
    assert r["actions"].shape == (6, 40, 2) and r["actions"].dtype == np.float32
    assert r["frames"].shape == (6, 41, 64, 64, 3) and r["frames"].dtype == np.uint8
    assert r["contacts"].shape == (6, 40) and r["contacts"].dtype == np.uint8 and r["contacts"].max() <= 5
    assert r["layout_index"].tolist() == [0, 1, 2, 0, 1, 2]            # balanced, round-robin
    assert np.all(np.abs(r["actions"]) <= 1)


def test_frames_and_states_replay_exactly(rollouts):
    layouts = diverse_layouts()[0][:3]
    for i in (0, 4):
        env = PointMazeEnv(maze=layouts[rollouts["layout_index"][i]])
        env.reset(seed=0, options={"state": rollouts["states"][i, 0]})
        for t, a in enumerate(rollouts["actions"][i]):
            np.testing.assert_array_equal(env.render_state(env.get_state()), rollouts["frames"][i, t])
            env.step(a)
            np.testing.assert_array_equal(env.get_state(), rollouts["states"][i, t + 1])   # MuJoCo is deterministic


def test_same_seed_same_data_and_another_seed_differs(rollouts):
    again = collect_maze_rollouts(diverse_layouts()[0][:3], trajectories=6, steps=40, seed=3, progress=False)
    for k in rollouts:
        np.testing.assert_array_equal(rollouts[k], again[k])
    other = collect_maze_rollouts(diverse_layouts()[0][:3], trajectories=6, steps=40, seed=4, progress=False)
    assert not np.array_equal(other["states"], rollouts["states"])


def test_policy_is_smooth_with_the_configured_statistics():
    cfg = MazePolicyConfig(std=0.3, correlation=0.8)      # small std: clipping hardly matters
    policy = MazeExplorationPolicy(cfg, np.random.default_rng(0))
    a = np.stack([policy() for _ in range(20_000)]).astype(np.float64)
    # std and lag-one correlation estimated from 20k correlated samples: a few percent of sampling error
    assert a.std(0) == pytest.approx([0.3, 0.3], rel=0.08)
    lag1 = [np.corrcoef(a[1:, k], a[:-1, k])[0, 1] for k in range(2)]
    assert lag1 == pytest.approx([0.8, 0.8], abs=0.03)


def test_exploration_moves_through_the_maze():
    r = collect_maze_rollouts([MEDIUM_MAZE], trajectories=10, steps=100, seed=0, progress=False)
    cells = [{xy_to_cell(MEDIUM_MAZE, *p) for p in traj[:, :2]} for traj in r["states"]]
    assert np.mean([len(c) for c in cells]) >= 4
    assert len(set().union(*cells)) >= 18                  # of the 26 open cells


@pytest.mark.parametrize("kwargs,match", [
    ({"trajectories": 0}, r"trajectories must be an integer in \[1, 100000\]"),
    ({"steps": 2.5}, "steps must be an integer"),
    ({"layouts": []}, "layouts must be a non-empty list"),
    ({"layouts": "medium"}, "layouts must be a non-empty list"),
    ({"layouts": [[[0]]]}, "rows and columns"),
    ({"mass_scale": 50.0}, r"mass_scale must be a finite number in \[0.1, 10\]"),
    ({"policy": MazePolicyConfig(std=-1.0)}, r"policy.std must be a finite number in \[0, 1\]"),
    ({"policy": MazePolicyConfig(correlation=1.5)}, r"policy.correlation must be a finite number in \[0, 1\]"),
])
def test_bad_arguments_are_refused(kwargs, match):
    args = {"layouts": [MEDIUM_MAZE], "trajectories": 2, "steps": 5, "progress": False, **kwargs}
    with pytest.raises(ValueError, match=match):
        collect_maze_rollouts(**args)
