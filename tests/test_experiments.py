"""One-command experiments: the grid a named experiment runs, its tables and curves, resuming and the CLI."""
from __future__ import annotations

import json

import pytest

from adajepa_mini.checkpoint import save_checkpoint
from adajepa_mini.experiments import EXPERIMENTS, QUICK, Experiment, Setting, cells, run_experiment


def test_named_grids_are_settings_x_planners_x_methods_x_seeds():
    exp = EXPERIMENTS["dynamics-shift"]
    grid = cells(exp)
    assert len(grid) == 4 * 2 * 3 * 3 and len({c.id for c in grid}) == len(grid)
    c = next(c for c in grid if c.id == "damping_50-gd-predfirst+enclast-s2")
    assert c.spec["eval"]["damping_scale"] == 50.0 and c.spec["eval"]["seeds"] == [2]
    assert c.spec["eval"]["mpc"] == {"max_steps": 30, "planner": "gd"} and c.spec["eval"]["episodes"] == 50
    assert c.spec["adapt"] == {"preset": "predfirst+enclast", "gate": 0.0}    # the paper's loop
    quick = cells(exp, quick=True)
    assert len(quick) == 4 * 2 * 3 and all(c.spec["eval"]["seeds"] == [0] for c in quick)
    gd = next(c for c in quick if "-gd-" in c.id).spec["eval"]["mpc"]
    assert "cem" not in gd and gd["gd"] == QUICK["mpc"]["gd"]             # a planner's sizes only for it
    assert len(cells(EXPERIMENTS["ablation-layers"])) == 4 * 1 * 7 * 3


def test_a_tiny_experiment_writes_paired_tables_and_resumes(tmp_path, tiny_maze_world, capsys):
    ds, model = tiny_maze_world(tmp_path)
    save_checkpoint(tmp_path / "tiny.pt", model, dataset={"path": str(tmp_path / "data"), **ds.meta["env_config"]})
    exp = Experiment("tiny", (Setting("damping 50", "tiny", {"env": "pointmaze", "maze": "medium",
                                                               "damping_scale": 50.0}),),
                     methods=("frozen", "predlast+enclast"), planners=("gd",))
    out = tmp_path / "x"
    r = run_experiment("tiny", quick=True, out=out, progress=False, experiment=exp, checkpoints=tmp_path, workers=1)
    assert r["cells"] == 2 and not r["failed"]
    rows = {row["method"]: row for row in r["rows"]}
    assert rows["frozen"]["at5"]["episodes"] == QUICK["episodes"] and "paired" not in rows["frozen"]
    p = rows["predlast+enclast"]["paired"]
    assert p["pairs"] == QUICK["episodes"] and p["both"] + p["neither"] + p["only_frozen"] + p["only_adapted"] == 4
    assert len(rows["frozen"]["cumulative"]) == QUICK["mpc"]["max_steps"]
    assert json.loads((out / "experiment.json").read_text())["rows"] == r["rows"]
    assert "| damping 50 | gd | predlast+enclast |" in (out / "table.md").read_text()
    assert (out / "curves.png").read_bytes()[:4] == b"\x89PNG"
    again = run_experiment("tiny", quick=True, out=out, progress=False, experiment=exp, checkpoints=tmp_path,
                           workers=1)
    assert again["rows"] == r["rows"]                                       # resumed: nothing recomputed
    assert len(json.loads((out / "summary.json").read_text())["skipped"]) == 2


def test_cli_names_the_valid_experiments(capsys):
    from adajepa_mini.cli import main
    assert main(["experiment", "table-9"]) == 2
    err = capsys.readouterr().err
    assert "dynamics-shift" in err and "layout-shift" in err
