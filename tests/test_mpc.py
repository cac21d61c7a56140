"""MPC loop and evaluation harness: stopping, determinism, batching, records, oracle, statistics."""
from dataclasses import replace

import numpy as np
import pytest


from adajepa_mini.data import sample_goals
from adajepa_mini.envs import PushObjEnv
from adajepa_mini.evaluation import EvalConfig, cumulative_success, evaluate, wilson_interval
from adajepa_mini.mpc import MPCConfig, Problem, ShiftSwitch, collect_records, run_episodes
from adajepa_mini.oracle import OracleConfig, run_oracle
from adajepa_mini.planning import CEMConfig, GDConfig

SMALL = MPCConfig(planner="cem", max_steps=3, cem=CEMConfig(samples=16, topk=4, iterations=2),
                  gd=GDConfig(steps=3))


@pytest.fixture(scope="module")
def setup(tmp_path_factory, tiny_world):
    root = tmp_path_factory.mktemp("mpc")
    ds, model = tiny_world(root, trajectories=30, steps=40)
    return root, ds, model


def problems(ds, n=4, seed=0):
    return [Problem(seed, i, g, PushObjEnv(g.shape)) for i, g in enumerate(sample_goals(ds["test"], n, seed=seed))]


def test_success_stops_an_episode(setup):
    _, ds, model = setup
    p = problems(ds, 1)[0]
    p.goal.goal_state = p.goal.start_state.copy()     # already at the goal: solved after the first chunk?
    p.goal.goal_state[5:] = 0
    rec = collect_records(model, [p], replace(SMALL, max_steps=5))[0]
    # the agent may drift while executing, so success is checked on the true state after the chunk
    assert rec.mpc_steps == len(rec.steps)
    if rec.success:
        assert rec.mpc_steps < 5 and rec.steps[-1].success
    far = problems(ds, 1, seed=3)[0]
    rec2 = collect_records(model, [far], replace(SMALL, max_steps=2))[0]
    assert rec2.mpc_steps == 2 and not rec2.success


def test_oracle_stops_on_success_and_solves_an_easy_goal(setup):
    _, ds, _ = setup
    g = sample_goals(ds["test"], 1, seed=5)[0]
    g.goal_state = g.start_state.copy()
    rec = run_oracle([Problem(0, 0, g, PushObjEnv(g.shape))], OracleConfig(samples=8, topk=2, iterations=1))[0]
    assert rec.success and rec.mpc_steps < 20 and rec.steps[-1].success and not any(s.success for s in rec.steps[:-1])


def test_same_seed_same_episode_records(setup):
    _, ds, model = setup
    a = collect_records(model, problems(ds), SMALL)
    b = collect_records(model, problems(ds), SMALL)
    def without_timing(records):  # plan_ms is wall-clock time; everything else must match exactly
        return [{**r.to_dict(), "steps": [{k: v for k, v in st.items() if k != "plan_ms"} for st in r.to_dict()["steps"]]}
                for r in records]
    assert without_timing(a) == without_timing(b)


@pytest.mark.parametrize("planner", ["cem", "gd"])
def test_batched_episodes_match_one_by_one(setup, planner):
    _, ds, model = setup
    cfg = replace(SMALL, planner=planner)
    batched = collect_records(model, problems(ds), cfg)
    single = [collect_records(model, [p], cfg)[0] for p in problems(ds)]
    for rb, rs in zip(batched, single):
        assert rb.success == rs.success and rb.mpc_steps == rs.mpc_steps
        np.testing.assert_allclose([s.state for s in rb.steps], [s.state for s in rs.steps], atol=1e-3)


def test_stream_yields_every_mpc_step_with_imagination(setup):
    _, ds, model = setup
    events = list(run_episodes(model, problems(ds, 2), SMALL))
    assert [e.step for e in events] == [0, 1, 2]
    ev = events[0]
    assert ev.imagined.shape == (2, 6, model.obs_dim) and len(ev.observations) == 2
    assert all(r.steps[0].pred_error > 0 for r in ev.episodes)


def test_evaluate_writes_json_with_the_issue_keys(setup, tmp_path):
    root, ds, model = setup
    from adajepa_mini.checkpoint import save_checkpoint
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, model, dataset={"path": str(root / "data")})
    out = tmp_path / "ev.json"
    r = evaluate(EvalConfig(checkpoint=str(ckpt), episodes=3, seeds=(0, 1), mpc=MPCConfig(max_steps=2), out=str(out)),
                 progress=False)
    for key in ("success_rate", "success_std", "per_seed", "plan_ms_median", "episodes", "config", "success_ci95"):
        assert key in r
    ep = r["episodes"][0]
    assert {"seed", "index", "success", "mpc_steps", "steps"} <= set(ep)
    assert {"pred_error", "plan_ms"} <= set(ep["steps"][0])
    assert out.exists() and out.with_suffix(".png").stat().st_size > 3000
    assert set(r["per_seed"]) == {"0", "1"} and len(r["episodes"]) == 6


def test_bad_evaluation_arguments_are_refused():
    with pytest.raises(ValueError, match="valid planners: cem, gd, oracle"):
        EvalConfig(checkpoint="x", mpc=MPCConfig(planner="mppi")).validate()
    with pytest.raises(ValueError, match="valid shapes"):
        EvalConfig(checkpoint="x", shape="star").validate()
    with pytest.raises(ValueError, match="valid shifts"):
        EvalConfig(checkpoint="x", shift="fog").validate()
    with pytest.raises(ValueError, match="valid envs"):
        EvalConfig(checkpoint="x", env="maze9").validate()


def test_wilson_interval_and_cumulative_success():
    lo, hi = wilson_interval(25, 50)
    assert lo == pytest.approx(0.366, abs=1e-3) and hi == pytest.approx(0.634, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0
    from adajepa_mini.mpc import EpisodeRecord
    recs = [EpisodeRecord(0, i, "T", [0] * 7, [0] * 7, success=s, mpc_steps=m)
            for i, (s, m) in enumerate([(True, 1), (True, 3), (False, 4)])]
    assert cumulative_success(recs, 4).tolist() == pytest.approx([1 / 3, 1 / 3, 2 / 3, 2 / 3])


# ------------------------------------------------------------------------------ a shift that switches on mid-episode
def _shift_run(model, goal, switch, max_steps=4):
    p = Problem(0, 0, goal, PushObjEnv(goal.shape), switch=switch)
    return list(run_episodes(model, [p], replace(SMALL, max_steps=max_steps)))


def test_shift_at_k_changes_the_frames_and_the_goal_from_step_k_on(setup):
    """Step K is the first to plan on a shifted frame and goal: event t carries the frame of time t + 1 (the one
    step t + 1 plans on), clean before K and dark from K on; the goal frame follows; before K the episode is the
    clean one, and the frame of time K surprises the model (its prediction error changes)."""
    _, ds, model = setup
    goal = sample_goals(ds["test"], 1, seed=2)[0]
    goal.goal_state = goal.goal_state.copy()
    goal.start_state = goal.start_state.copy()
    k = 2
    shifted, clean = _shift_run(model, goal, ShiftSwitch(at=k, shift="dark")), _shift_run(model, goal, None)
    camera, dark = PushObjEnv(goal.shape), PushObjEnv(goal.shape, shift="dark")
    assert len(shifted) == 4
    for ev in shifted:
        state = np.array(ev.episodes[0].steps[ev.step].state)  # (the record grows after the event)
        frame, goal_frame = ev.observations[0]["pixels"], ev.goal_pixels[0]
        on = ev.step + 1 >= k
        assert np.array_equal(frame, (dark if on else camera).render_state(state)), ev.step
        assert np.array_equal(frame, camera.render_state(state)) == (not on), ev.step
        assert np.array_equal(goal_frame, (dark if on else camera).render_state(goal.goal_state)), ev.step
    a, b = shifted[-1].episodes[0].steps, clean[-1].episodes[0].steps
    assert [s.state for s in a[:k]] == [s.state for s in b[:k]]  # steps < K plan on clean frames: the clean run's
    assert [s.pred_error for s in a[:k - 1]] == [s.pred_error for s in b[:k - 1]]
    assert a[k - 1].pred_error != b[k - 1].pred_error  # the chunk of step K - 1 returned the first dark frame


def test_shift_at_0_is_the_env_built_with_the_shift(setup):
    _, ds, model = setup
    goal = sample_goals(ds["test"], 1, seed=2)[0]
    switched = _shift_run(model, goal, ShiftSwitch(at=0, shift="snp5"), max_steps=2)
    built = list(run_episodes(model, [Problem(0, 0, goal, PushObjEnv(goal.shape, shift="snp5"))],
                              replace(SMALL, max_steps=2)))
    for x, y in zip(switched, built):
        assert np.array_equal(x.observations[0]["pixels"], y.observations[0]["pixels"])
        assert np.array_equal(x.goal_pixels[0], y.goal_pixels[0])
        assert x.episodes[0].steps[x.step].pred_error == y.episodes[0].steps[y.step].pred_error


def test_evaluate_shift_at_builds_clean_envs_that_switch_and_records_it(setup, tmp_path):
    root, ds, model = setup
    from adajepa_mini.checkpoint import save_checkpoint
    from adajepa_mini.evaluation import make_problems
    from adajepa_mini.result_files import command_of
    from adajepa_mini.tables import setting_of

    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, model, dataset={"path": str(root / "data")})
    cfg = EvalConfig(checkpoint=str(ckpt), shift="dark", shift_at=1, episodes=2, seeds=(0,), mpc=MPCConfig(max_steps=2))
    probs = make_problems(cfg.validate(), str(root / "data"), physics={})
    assert all(p.env.shift is None and p.switch == ShiftSwitch(1, "dark", 0.5) for p in probs)
    assert probs[0].switch is not probs[1].switch  # each episode its own (the viewer changes one mid-run)
    r = evaluate(cfg, progress=False)
    assert r["config"]["shift_at"] == 1 and r["config"]["shift"] == "dark"
    assert setting_of(r["config"]) == "T / dark from step 1" and "from step 1" in cfg.title()
    assert "--shift-at 1" in command_of(r["config"]) and "--shift-at" not in command_of({**r["config"], "shift_at": 0})
    assert make_problems(replace(cfg, shift_at=0).validate(), str(root / "data"), physics={})[0].env.shift == "dark"


@pytest.mark.parametrize("kwargs,match", [
    ({"shift_at": 3}, r"shift_at=3 has no effect without a shift .*valid|one of blur, snp1"),
    ({"shift": "dark", "shift_at": 20}, r"shift_at must be an integer in \[0, 19\] .*max_steps 20.*got 20"),
    ({"shift": "dark", "shift_at": 5, "mpc": MPCConfig(max_steps=5)}, r"in \[0, 4\].*got 5"),
    ({"shift": "dark", "shift_at": -1}, r"in \[0, 19\].*got -1"),
    ({"shift": "dark", "shift_at": 2.0}, r"shift_at must be an integer"),
    ({"shift": "dark", "shift_at": True}, r"shift_at must be an integer"),
    ({"env": "pointmaze", "shift_at": 3}, r"shift_at=3 has no effect with env 'pointmaze' \(it has no visual shift"),
    ({"shift": "dark", "shift_at": 3, "mpc": MPCConfig(planner="oracle")}, r"shift_at=3 has no effect with planner "
                                                                           r"'oracle'"),
])
def test_bad_shift_at_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EvalConfig(checkpoint="x", **kwargs).validate()


def test_a_shift_switch_on_pointmaze_is_refused_before_the_first_step(tiny_maze_world, tmp_path):
    from adajepa_mini.envs import PointMazeEnv
    from adajepa_mini.evaluation import maze_problems

    _, model = tiny_maze_world(tmp_path)
    p = maze_problems(EvalConfig(env="pointmaze", episodes=1, seeds=(0,), mpc=MPCConfig(planner="oracle")))[0]
    assert isinstance(p.env, PointMazeEnv)
    p.switch = ShiftSwitch(2, "dark")
    with pytest.raises(ValueError, match="PointMazeEnv has no visual shift"):
        next(run_episodes(model, [p], SMALL))
