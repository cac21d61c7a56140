"""Evaluation on PointMaze: config checks, goal problems per seed, and evaluate / compare / oracle runs."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from adajepa_mini.adaptation import AdaptConfig, make_adapter_factory
from adajepa_mini.checkpoint import save_checkpoint
from adajepa_mini.compare import compare
from adajepa_mini.envs.layouts import diverse_layouts, heldout_tasks, medium_tasks
from adajepa_mini.envs.pointmaze import success
from adajepa_mini.evaluation import EvalConfig, evaluate, make_problems, maze_problems
from adajepa_mini.mpc import MPCConfig
from adajepa_mini.planning import GDConfig

GD = MPCConfig(planner="gd", max_steps=2, gd=GDConfig(steps=3))


def maze_cfg(**kw) -> EvalConfig:
    return EvalConfig(**{**dict(checkpoint="m.pt", env="pointmaze", episodes=4, seeds=(0,), mpc=GD), **kw})


@pytest.mark.parametrize("kw,match", [
    (dict(shape="L"), r"shape='L' has no effect with env 'pointmaze'"),
    (dict(shift="blur"), r"shift='blur' has no effect with env 'pointmaze'"),
    (dict(data="x"), r"data='x' has no effect with env 'pointmaze'"),
    (dict(maze="large"), r"maze: unknown maze 'large'; valid mazes: medium, heldout"),
    (dict(mass_scale=0.01), r"mass_scale"),
    (dict(damping_scale=-1.0), r"damping_scale"),
    (dict(env="pushobj", mass_scale=0.2), r"mass_scale=0.2 has no effect with env 'pushobj'"),
    (dict(env="pushobj", damping_scale=20.0), r"damping_scale=20.0 has no effect with env 'pushobj'"),
    (dict(env="pushobj", maze="heldout"), r"maze='heldout' has no effect with env 'pushobj'"),
])
def test_bad_or_ineffective_maze_options_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        maze_cfg(**kw).validate()


def test_problems_are_fixed_by_the_seed_and_come_from_the_goal_generators():
    cfg = maze_cfg(episodes=50, seeds=(0, 1), mass_scale=0.2, damping_scale=20.0)
    problems = make_problems(cfg, None)
    assert len(problems) == 100 and [p.index for p in problems[:3]] == [0, 1, 2]
    again = make_problems(cfg, None)
    assert all(np.array_equal(a.goal.start_state, b.goal.start_state) and np.array_equal(a.goal.goal_state, b.goal.goal_state)
               for a, b in zip(problems, again))
    ref = medium_tasks(50, np.random.default_rng(0))
    assert all(np.array_equal(p.goal.goal_state, t.goal_state) for p, t in zip(problems[:50], ref))
    assert not np.array_equal(problems[0].goal.goal_state, problems[50].goal.goal_state)
    assert all(p.env.mass_scale == 0.2 and p.env.damping_scale == 20.0 for p in problems)
    p = problems[0]
    assert np.array_equal(p.goal.goal_pixels, p.env.render_state(p.goal.goal_state))


def test_heldout_problems_are_the_heldout_tasks_balanced_over_the_layouts():
    problems = make_problems(maze_cfg(maze="heldout", episodes=50), None)
    ref = {tuple(t.goal_state) for t in heldout_tasks(0)}
    assert {tuple(p.goal.goal_state) for p in problems} == ref
    held = diverse_layouts()[1]
    five = make_problems(maze_cfg(maze="heldout", episodes=5), None)
    assert [p.env.layout for p in five] == list(held) and [p.goal.shape for p in five] == [f"heldout{k}" for k in range(5)]


@pytest.mark.parametrize("maze", ["medium", "heldout"])
def test_maze_problems_of_chosen_indices_are_those_episodes(maze):
    """``indices`` builds only those episodes, the same ones as the whole seed (the viewer's one episode)."""
    cfg = maze_cfg(maze=maze, episodes=12, seeds=(3, 4), damping_scale=50.0)
    every, some = maze_problems(cfg), maze_problems(cfg, indices=[7, 2])
    assert [(p.seed, p.index) for p in some] == [(3, 2), (3, 7), (4, 2), (4, 7)]
    for p in some:
        ref = every[(p.seed - 3) * 12 + p.index]
        assert np.array_equal(p.goal.start_state, ref.goal.start_state) and p.goal.shape == ref.goal.shape
        assert np.array_equal(p.goal.goal_pixels, ref.goal.goal_pixels) and p.env.layout == ref.env.layout
        assert p.env.damping_scale == 50.0
    with pytest.raises(ValueError, match=r"indices must be an integer in \[0, 11\], got 12"):
        maze_problems(cfg, indices=[12])


def test_evaluate_gd_on_pointmaze_with_success_from_the_env(tmp_path, tiny_maze_world):
    _, model = tiny_maze_world(tmp_path)
    cfg = maze_cfg(out=str(tmp_path / "r.json"), mass_scale=0.2)
    r = evaluate(cfg, model=model, progress=False)
    assert r["n_episodes"] == 4 and 0.0 <= r["success_rate"] <= 1.0 and r["noop_success_rate"] == 0.0
    for e in r["episodes"]:
        final = np.array(e["steps"][-1]["state"])
        assert e["success"] == bool(success(final, np.array(e["goal_state"])))
        assert e["success"] == (e["final_pos_err"] < 0.5) and len(final) == 4
    saved = json.loads((tmp_path / "r.json").read_text())
    assert saved["config"]["env"] == "pointmaze" and saved["config"]["mass_scale"] == 0.2
    assert (tmp_path / "r.png").exists()
    again = evaluate(replace(cfg, out=None), model=model, progress=False)
    assert [e["steps"][-1]["state"] for e in again["episodes"]] == [e["steps"][-1]["state"] for e in r["episodes"]]


def test_compare_cem_frozen_and_adapted_on_pointmaze(tmp_path, tiny_maze_world):
    ds, model = tiny_maze_world(tmp_path)
    save_checkpoint(tmp_path / "m.pt", model, dataset={"path": str(tmp_path / "data"), **ds.meta["env_config"]})
    save_checkpoint(tmp_path / "push.pt", model, dataset={"path": str(tmp_path / "data"), "shapes": ["T"]})
    cem = MPCConfig(max_steps=2)
    cem.cem.samples, cem.cem.topk, cem.cem.iterations = 16, 4, 2
    cfg = maze_cfg(checkpoint=str(tmp_path / "m.pt"), episodes=2, mpc=cem, damping_scale=20.0)
    out = compare(cfg, ["predlast+enclast"], out=str(tmp_path / "c.json"), progress=False, command="test")
    res = out["results"]
    assert [e["goal_state"] for e in res["frozen"]["episodes"]] == [e["goal_state"] for e in res["predlast+enclast"]["episodes"]]
    assert all(st["adapt"] is not None for e in res["predlast+enclast"]["episodes"] for st in e["steps"])
    assert "PointMaze medium / damping 20" in cfg.title()
    with pytest.raises(ValueError, match="trained on pushobj data, not pointmaze"):
        compare(replace(cfg, checkpoint=str(tmp_path / "push.pt")), ["predlast+enclast"], progress=False)


def test_oracle_plans_on_the_true_maze_simulator():
    cfg = EvalConfig(env="pointmaze", episodes=2, seeds=(0,), mpc=MPCConfig(planner="oracle", max_steps=3))
    r = evaluate(cfg, progress=False)
    start = [np.linalg.norm(np.subtract(e["goal_state"][:2], e["start_state"][:2])) for e in r["episodes"]]
    assert r["n_episodes"] == 2
    # three chunks of simulator-planned forces bring the ball closer to the goal than it started
    assert all(e["min_pos_err"] < s for e, s in zip(r["episodes"], start))
    with pytest.raises(ValueError, match="adapt"):
        evaluate(cfg, adapter_factory=make_adapter_factory(AdaptConfig(preset="predlast+enclast")), progress=False)


def test_oracle_maze_cost_follows_the_walls_and_is_the_oracles_own_knob():
    from adajepa_mini.envs.layouts import MEDIUM_MAZE, cell_to_xy
    from adajepa_mini.oracle import goal_cost
    cfg = EvalConfig(env="pointmaze", episodes=1, seeds=(0,), mpc=MPCConfig(planner="oracle", max_steps=1))
    p = make_problems(cfg, None, None)[0]
    p.goal.goal_state[:2] = cell_to_xy(MEDIUM_MAZE, 1, 1)         # behind the wall of cell (1, 3) from (1, 5)
    point = np.array([*cell_to_xy(MEDIUM_MAZE, 1, 5), 0.0, 0.0])
    straight, geodesic = goal_cost(p, "straight")(point), goal_cost(p, "geodesic")(point)
    assert straight == pytest.approx(4 / 0.5) and geodesic > 1.3 * straight   # around the walls, not through
    assert EvalConfig.oracle_maze_cost == "geodesic"
    with pytest.raises(ValueError, match="oracle_maze_cost: unknown maze cost 'bfs'"):
        replace(cfg, oracle_maze_cost="bfs").validate()
    with pytest.raises(ValueError, match="oracle_maze_cost='straight' has no effect with planner 'gd'"):
        maze_cfg(oracle_maze_cost="straight").validate()


def test_cli_evaluates_pointmaze_and_names_the_flag_it_refuses(tmp_path, capsys):
    from adajepa_mini.cli import main

    base = ["evaluate", "--env", "pointmaze", "--planner", "oracle", "--episodes", "1", "--seeds", "0", "--quiet"]
    assert main(base + ["--max-steps", "1", "--damping-scale", "20", "--out", str(tmp_path / "o.json")]) == 0
    assert json.loads((tmp_path / "o.json").read_text())["config"]["damping_scale"] == 20.0
    capsys.readouterr()
    assert main(base + ["--shape", "L"]) == 2
    assert "--shape" in capsys.readouterr().err
    assert main(["evaluate", "--mass-scale", "0.2", "--planner", "oracle", "--quiet"]) == 2
    assert "--mass-scale" in capsys.readouterr().err


def test_planning_objective_is_the_papers_per_task_unless_set():
    from adajepa_mini.envs import PLANNING_OBJECTIVES, PointMazeEnv, PushObjEnv
    assert PointMazeEnv(maze="medium").planning_objective() == ("all", 0.0)
    assert PointMazeEnv(maze=diverse_layouts()[1][0]).planning_objective() == ("all", 1.0)
    assert PushObjEnv().planning_objective() == ("staged", 1.0) == PLANNING_OBJECTIVES["pushobj"]
    got = {maze: (maze_cfg(maze=maze).to_dict()["cost_mode"], maze_cfg(maze=maze).to_dict()["alpha"])
           for maze in ("medium", "heldout")}
    assert got == {"medium": ("all", 0.0), "heldout": ("all", 1.0)}
    push = EvalConfig(checkpoint="x").to_dict()
    assert (push["cost_mode"], push["alpha"]) == ("staged", 1.0)
    mine = maze_cfg(mpc=MPCConfig(planner="gd", cost_mode="last", alpha=2.0)).to_dict()
    assert (mine["cost_mode"], mine["alpha"]) == ("last", 2.0)        # a set value is kept
    assert MPCConfig(alpha=3.0).with_objective(("all", 0.0)) == MPCConfig(cost_mode="all", alpha=3.0)


def test_episodes_plan_with_the_task_objective_when_left_unset(tmp_path, tiny_maze_world):
    _, model = tiny_maze_world(tmp_path)
    gd = GDConfig(steps=3)
    finals = {}
    for name, mpc in {"unset": MPCConfig(planner="gd", max_steps=2, gd=gd),
                      "paper": MPCConfig(planner="gd", max_steps=2, gd=gd, cost_mode="all", alpha=0.0),
                      "other": MPCConfig(planner="gd", max_steps=2, gd=gd, cost_mode="last", alpha=1.0)}.items():
        r = evaluate(maze_cfg(episodes=2, mpc=mpc), model=model, progress=False)
        finals[name] = [e["steps"][-1]["state"] for e in r["episodes"]]
    assert finals["unset"] == finals["paper"] and finals["other"] != finals["paper"]


def test_maze_path_panels_from_a_compare_result(tmp_path, tiny_maze_world):
    from adajepa_mini import tables
    from adajepa_mini.result_files import write_result

    ds, model = tiny_maze_world(tmp_path)
    save_checkpoint(tmp_path / "m.pt", model, dataset={"path": str(tmp_path / "data"), **ds.meta["env_config"]})
    cfg = maze_cfg(checkpoint=str(tmp_path / "m.pt"), episodes=3)
    out = compare(cfg, ["predlast+enclast"], progress=False, command="test")
    write_result(tmp_path / "c.json", out)
    full = tables.read_result(tmp_path / "c.json", episodes=True)
    panels, method = tables.maze_panels(full, None, 2)
    assert method == "predlast+enclast" and len(panels) == 2
    for p in panels:  # both paths start at the episode's start and have one point per executed MPC step
        f, a = p["paths"]["frozen"], p["paths"][method]
        assert f[0] == a[0] and len(f) >= 2 and np.asarray(f).shape[1] == 4
    assert tables.main(["maze-paths", str(tmp_path / "p.png"), str(tmp_path / "c.json")]) == 0
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="its adapted methods: predlast\\+enclast"):
        tables.maze_panels(full, "lora", 2)
    with pytest.raises(ValueError, match=r"panels must be an integer in \[1, 24\]"):
        tables.maze_panels(full, None, 0)


def test_maze_path_panels_from_episode_records_put_the_solved_by_adaptation_first(tmp_path, tiny_maze_world):
    from adajepa_mini.inspection import maze_episode_panels
    from adajepa_mini.mpc import collect_records

    _, model = tiny_maze_world(tmp_path)
    problems = make_problems(maze_cfg(maze="heldout", episodes=5), None)
    frozen = collect_records(model, problems, GD)
    adapted = collect_records(model, problems, GD, make_adapter_factory(AdaptConfig())(model, len(problems)))
    adapted[3].success = True  # the verdicts decide the order; mark one episode solved only by adaptation
    frozen[3].success = False
    panels = maze_episode_panels(frozen, adapted, "predlast+enclast", 5)
    assert panels[0]["title"] == "seed 0 #3: frozen failed, adapted solved"
    held = diverse_layouts()[1]
    for p in panels:
        k = int(p["title"].split("#")[1].split(":")[0])
        assert p["layout"] == held[int(problems[k].goal.shape.removeprefix("heldout"))]
        assert p["goal"] == list(problems[k].goal.goal_state)
        for name, rec in (("frozen", frozen[k]), ("predlast+enclast", adapted[k])):
            assert np.array_equal(p["paths"][name], [rec.start_state] + [s.state for s in rec.steps])
    assert maze_episode_panels([r.to_dict() for r in frozen], [r.to_dict() for r in adapted], "predlast+enclast",
                               5) == panels


def test_device_is_checked_before_any_work(capsys):
    import torch
    from adajepa_mini.cli import main
    from viewer.__main__ import main as viewer_main
    with pytest.raises(ValueError, match="unknown device 'tpu'; valid choices: 'cpu', 'cuda'"):
        maze_cfg(device="tpu").validate()
    with pytest.raises(ValueError, match="device='cuda' has no effect with planner 'oracle'"):
        EvalConfig(env="pointmaze", device="cuda", mpc=MPCConfig(planner="oracle")).validate()
    assert viewer_main(["--device", "tpu", "--port", "0"]) == 2 and "unknown device 'tpu'" in capsys.readouterr().err
    if not torch.cuda.is_available():   # a CPU-only machine names what is missing
        assert main(["compare", "--checkpoint", "adajepa_mini/checkpoints/pointmaze.pt", "--env", "pointmaze",
                     "--device", "cuda", "--quiet"]) == 2
        assert "CUDA is not available" in capsys.readouterr().err
