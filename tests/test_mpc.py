"""MPC loop and evaluation harness: stopping, determinism, batching, records, oracle, statistics."""
from dataclasses import replace

import numpy as np
import pytest


from adajepa_mini.data import sample_goals
from adajepa_mini.envs import PushObjEnv
from adajepa_mini.evaluation import EvalConfig, cumulative_success, evaluate, wilson_interval
from adajepa_mini.mpc import MPCConfig, Problem, collect_records, run_episodes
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
