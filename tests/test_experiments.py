"""One-command experiments: the grid a named experiment runs, its tables and curves, resuming and the CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest

from adajepa_mini.checkpoint import save_checkpoint
from adajepa_mini.experiments import (EXPERIMENTS, QUICK, Experiment, Setting, cells, lr_steps_buffer, presets,
                                      run_experiment, seed_groups)
from adajepa_mini.grid_figures import FIGURES, heatmaps, latency_bars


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
    methods = dict(lr_steps_buffer())
    assert len(methods) == 1 + 3 * 3 * 4 + 1 and methods["frozen"] == {"preset": "frozen"}
    assert methods["lr3-U2-hard5"] == {"preset": "predlast+enclast", "lr_scale": 3.0, "steps": 2, "buffer": "hard"}
    assert methods["lr1-U1-recent10"] == {"preset": "predlast+enclast", "buffer_size": 10}
    assert methods["no stop-grad"]["stop_grad"] is False
    # the variant at every default is the preset's own spec: the same cells as shape-shift's (--reuse)
    assert methods["lr1-U1-recent5"] == {"preset": "predlast+enclast"} == dict(EXPERIMENTS["shape-shift"].methods)[
        "predlast+enclast"]
    assert methods["lr1-U2-none"] == {"preset": "predlast+enclast", "steps": 2, "buffer": "none"}
    ablation = cells(EXPERIMENTS["ablation-lr-steps-buffer"], quick=True)
    assert {c.spec["eval"]["shape"] for c in ablation} == {"T", "square"}   # the paper's seen and unseen shape
    for c in ablation:    # every variant is a valid AdaptConfig (checked as a cell would)
        from adajepa_mini.cells import config_from_dict
        from adajepa_mini.adaptation import AdaptConfig
        config_from_dict(AdaptConfig, c.spec["adapt"]).validate()


def test_every_named_grid_has_valid_cell_ids():
    from adajepa_mini.sweep import check_cells
    for exp in EXPERIMENTS.values():
        check_cells(cells(exp))      # refuses an id that cannot name a file, or one used twice
    shapes = {c.id.split("-gd-")[0] for c in cells(EXPERIMENTS["shape-shift"]) if "-gd-" in c.id}
    assert shapes == {"T", "L", "Z", "plus", "I", "smallT", "square"}


def test_heatmaps_place_each_variant_at_its_lr_and_steps(tmp_path):
    rows = [{"setting": "T", "planner": "gd", "method": "frozen", "at20": {"success": 0.5}}]
    rows += [{"setting": "T", "planner": "gd", "method": m, "at20": {"success": 0.5 + 0.1 * i}, "paired": {}}
             for i, m in enumerate(["lr1-U1-none", "lr3-U2-none", "lr1-U1-hard5"])]
    grids = heatmaps(rows, tmp_path / "h.png")
    assert (tmp_path / "h.png").read_bytes()[:4] == b"\x89PNG" and set(grids) == {("T", "none"), ("T", "hard5")}
    np.testing.assert_allclose(grids[("T", "none")], [[0.0, np.nan], [np.nan, 10.0]])   # U x lr, gain in points
    np.testing.assert_allclose(grids[("T", "hard5")], [[20.0, np.nan], [np.nan, np.nan]])


def test_replans_both_compares_only_the_problems_both_solve():
    from adajepa_mini.experiments import replans_both
    ep = lambda i, ok, n: {"seed": 0, "index": i, "success": ok, "mpc_steps": n}  # noqa: E731
    frozen = [ep(0, True, 20), ep(1, True, 10), ep(2, False, 30)]
    adapted = [ep(0, True, 12), ep(1, False, 30), ep(2, True, 25)]
    assert replans_both(frozen, adapted) == {"episodes": 1, "frozen": 20.0, "adapted": 12.0}
    assert replans_both(frozen, [ep(0, False, 30)]) == {"episodes": 0, "frozen": None, "adapted": None}


def test_every_named_figure_is_drawn_and_latency_bars_write_a_png(tmp_path):
    assert all(set(e.figures) <= set(FIGURES) for e in EXPERIMENTS.values())
    assert "latency" in EXPERIMENTS["latency"].figures and "heatmaps" in EXPERIMENTS["ablation-lr-steps-buffer"].figures
    rows = [{"setting": "dark", "planner": p, "method": m, "plan_ms": 10.0, "adapt_ms": a, "replans_to_success": r}
            for p in ("cem", "gd") for m, a, r in (("frozen", None, None), ("lora", 2.5, 7.0))]
    rows[1]["replans_both"] = {"episodes": 3, "frozen": 9.0, "adapted": 7.0}
    latency_bars(rows, tmp_path / "latency.png")
    assert (tmp_path / "latency.png").read_bytes()[:4] == b"\x89PNG"


def test_seed_groups_fold_seeds_of_one_cell_in_first_seen_order():
    assert seed_groups(["a-gd-x-s0", "b-s2", "a-gd-x-s1", "plain"]) == ["a-gd-x-s{0,1}", "b-s2", "plain"]


def test_a_tiny_experiment_writes_paired_tables_and_resumes(tmp_path, tiny_maze_world, capsys):
    ds, model = tiny_maze_world(tmp_path)
    save_checkpoint(tmp_path / "tiny.pt", model, dataset={"path": str(tmp_path / "data"), **ds.meta["env_config"]})
    exp = Experiment("tiny", (Setting("damping 50", "tiny", {"env": "pointmaze", "maze": "medium",
                                                               "damping_scale": 50.0}),),
                     methods=presets("frozen", "predlast+enclast"), planners=("gd",))
    out = tmp_path / "x"
    part = run_experiment("tiny", quick=True, out=out, progress=False, experiment=exp, checkpoints=tmp_path,
                          workers=1, only="*-frozen-*")                      # a slice first: frozen only
    assert [row["method"] for row in part["rows"]] == ["frozen"]
    assert part["not_run"] == ["damping_50-gd-predlast+enclast-s0"]
    assert "Partial: 1 of 2 cells not run yet" in (out / "table.md").read_text()
    r = run_experiment("tiny", quick=True, out=out, progress=False, experiment=exp, checkpoints=tmp_path, workers=1)
    assert r["cells"] == 2 and not r["failed"] and not r["not_run"]
    assert "Partial" not in (out / "table.md").read_text()
    rows = {row["method"]: row for row in r["rows"]}
    assert rows["frozen"]["at5"]["episodes"] == QUICK["episodes"] and "paired" not in rows["frozen"]
    p = rows["predlast+enclast"]["paired"]
    assert p["pairs"] == QUICK["episodes"] and p["both"] + p["neither"] + p["only_frozen"] + p["only_adapted"] == 4
    assert len(rows["frozen"]["cumulative"]) == QUICK["mpc"]["max_steps"]
    assert rows["frozen"]["plan_ms"] > 0 and rows["frozen"]["adapt_ms"] is None      # latency columns
    assert rows["predlast+enclast"]["adapt_ms"] > 0
    both = rows["predlast+enclast"]["replans_both"]
    assert both["episodes"] == p["both"] and (both["frozen"] is None) == (p["both"] == 0)
    assert json.loads((out / "experiment.json").read_text())["rows"] == r["rows"]
    assert "| damping 50 | gd | predlast+enclast |" in (out / "table.md").read_text()
    assert (out / "curves.png").read_bytes()[:4] == b"\x89PNG"
    again = run_experiment("tiny", quick=True, out=out, progress=False, experiment=exp, checkpoints=tmp_path,
                           workers=1)
    assert again["rows"] == r["rows"]                                       # resumed: nothing recomputed
    assert len(json.loads((out / "summary.json").read_text())["skipped"]) == 2
    assert rows["frozen"] == part["rows"][0]                                # the slice's cell was not rerun
    copied = run_experiment("tiny", quick=True, out=tmp_path / "y", progress=False, experiment=exp,
                            checkpoints=tmp_path, workers=1, reuse=[out])     # another grid sharing its cells
    assert copied["rows"] == r["rows"]
    assert "2 cells are copies of the same cells" in (tmp_path / "y" / "table.md").read_text()


def test_cli_names_the_valid_experiments(capsys):
    from adajepa_mini.cli import main
    assert main(["experiment", "table-9"]) == 2
    err = capsys.readouterr().err
    assert "dynamics-shift" in err and "layout-shift" in err


def test_data_scale_trains_only_the_models_its_chosen_cells_need_and_scores_seen_and_unseen_shapes(tmp_path):
    from adajepa_mini.experiments import cells, data_scale_experiment, data_scale_models, run_data_scale
    models = data_scale_models(True, tmp_path / "x")
    assert [m.id for m in models] == ["K1-n8", "K2-n8"]
    assert models[1].spec["collect"] == {"shapes": ["T", "L"], "trajectories": 16, "seed": 0}
    full = data_scale_models(False, tmp_path / "y")
    assert len(full) == 9 and full[-1].spec["collect"]["shapes"] == ["T", "L", "Z", "+"]
    assert len(cells(data_scale_experiment(False), False, tmp_path / "y" / "work")) == 9 * 7 * 2 * 3
    out = tmp_path / "x"
    part = run_data_scale(quick=True, out=out, progress=False, workers=1, only="K1-n8_*")  # goals: the shipped split
    k1_model = out / "work" / "K1-n8" / "run" / "model.pt"
    assert k1_model.is_file() and not (out / "work" / "K2-n8").exists()      # only the model its cells need
    assert len(part["not_run"]) == 6 and {r["model"] for r in part["models"]} == {"K1-n8"}
    trained = k1_model.stat().st_mtime_ns
    r = run_data_scale(quick=True, out=out, progress=False, workers=1)
    assert k1_model.stat().st_mtime_ns == trained                             # not trained again
    assert not r["failed"] and len(r["models"]) == 2 * 2 and len(r["rows"]) == 2 * 3 * 2
    k1 = next(row for row in r["models"] if row["model"] == "K1-n8" and row["method"] == "frozen")
    assert set(k1["by_shape"]) == {"T", "L", "I"}
    assert k1["seen"] == k1["by_shape"]["T"]                                  # K=1 trains on T only
    assert k1["unseen"] == (k1["by_shape"]["L"] + k1["by_shape"]["I"]) / 2
    assert set(json.loads((out / "models.json").read_text())) == {"K1-n8", "K2-n8"}
    assert "| 2 | 16 | predlast+enclast |" in (out / "table.md").read_text()
    assert r["largest_frozen"]["model"] == "K2-n8" and (out / "data_scale.png").is_file()
