"""PointMaze datasets through ``collect``: layout, determinism, layout balance, verification and refusals."""
from __future__ import annotations

import json

import numpy as np
import pytest

from adajepa_mini.cli import main
from adajepa_mini.data import CollectConfig, DatasetError, WindowDataset, collect, load_dataset
from adajepa_mini.envs import MEDIUM_MAZE, diverse_layouts
from adajepa_mini.envs.layouts import get_layout, xy_to_cell


def _collect(out, **kw):
    args = dict(out=str(out), env="pointmaze", maze="diverse", trajectories=50, steps=20, seed=3, test_fraction=0.2)
    collect(CollectConfig(**{**args, **kw}), progress=False)
    return load_dataset(out)


@pytest.fixture(scope="module")
def diverse(tmp_path_factory):
    return _collect(tmp_path_factory.mktemp("maze") / "ds")


def test_arrays_have_the_pointmaze_layout(diverse):
    tr, te = diverse["train"], diverse["test"]
    assert (len(tr), len(te)) == (40, 10)  # every held-out trajectory is kept (no block to touch)
    assert tr.states.shape == (40, 21, 4) and tr.states.dtype == np.float64
    assert tr.actions.shape == (40, 20, 2) and tr.actions.dtype == np.float32
    assert tr.frames.shape == (40, 21, 64, 64, 3) and tr.frames.dtype == np.uint8
    assert tr.contacts.shape == (40, 20) and tr.layout_index.shape == (40,) and tr.shapes == []
    assert np.abs(tr.actions).max() <= 1.0
    assert len(diverse.meta["stats"]["proprio_mean"]) == 4 and len(diverse.meta["stats"]["action_mean"]) == 10
    b = WindowDataset(tr).batch(np.arange(3))
    assert b["proprio"].shape == (3, 4, 4) and b["actions"].shape == (3, 3, 10)
    assert np.allclose(b["proprio"].numpy(), b["state"].numpy(), atol=1e-5)  # proprio = x, y, vx, vy


def test_layout_index_names_the_layout_each_trajectory_ran_in(diverse):
    layouts = [tuple(tuple(int(c) for c in row) for row in x.split("/")) for x in diverse.meta["env_config"]["layouts"]]
    assert tuple(layouts) == diverse_layouts()[0]
    for split in (diverse["train"], diverse["test"]):
        for states, k in zip(split.states, split.layout_index):
            layout = get_layout(layouts[k])
            assert all(layout[r][c] == 0 for r, c in (xy_to_cell(layout, x, y) for x, y in states[:, :2]))


def test_diverse_is_balanced_over_the_25_training_layouts(diverse):
    index = np.concatenate([diverse["train"].layout_index, diverse["test"].layout_index])
    assert np.bincount(index, minlength=25).tolist() == [2] * 25
    assert diverse.meta["summary"]["per_layout"] == [2] * 25


def test_same_seed_same_data_other_seed_other_data(tmp_path, diverse):
    again = _collect(tmp_path / "a")
    for name in ("states", "actions", "frames", "contacts", "layout_index"):
        assert np.array_equal(getattr(again["train"], name), getattr(diverse["train"], name))
    other = _collect(tmp_path / "b", seed=4)
    assert not np.array_equal(other["train"].states, diverse["train"].states)


def test_medium_maze_dataset(tmp_path):
    ds = _collect(tmp_path / "m", maze="medium", trajectories=6, test_fraction=0.0)
    assert ds.meta["env_config"]["layouts"] == ["/".join("".join(map(str, r)) for r in MEDIUM_MAZE)]
    assert (ds["train"].layout_index == 0).all() and len(ds["test"]) == 0


@pytest.mark.parametrize("kw,match", [
    (dict(maze="large"), r"maze: unknown maze 'large'; valid mazes: medium, diverse"),
    (dict(shapes=("L",)), r"shapes=\('L',\) has no effect with env 'pointmaze'"),
    (dict(env="pushobj"), r"maze='diverse' has no effect with env 'pushobj'"),
    (dict(contact_friction=1.0), r"contact_friction=1.0 has no effect with env 'pointmaze'"),
    (dict(inertia="lineage"), r"inertia='lineage' has no effect with env 'pointmaze'"),
])
def test_bad_maze_options_are_refused_before_work(tmp_path, kw, match):
    cfg = CollectConfig(**{**dict(out=str(tmp_path / "x"), env="pointmaze", maze="diverse"), **kw})
    with pytest.raises(ValueError, match=match):
        collect(cfg, progress=False)
    assert not (tmp_path / "x").exists()


def test_cli_refuses_a_bad_maze_name_listing_the_choices(tmp_path, capsys):
    assert main(["collect", "--env", "pointmaze", "--maze", "big", "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "--maze" in capsys.readouterr().err


def test_a_layout_index_out_of_range_is_refused(tmp_path):
    _collect(tmp_path / "ds", maze="medium", trajectories=4, test_fraction=0.0)
    meta = json.loads((tmp_path / "ds" / "meta.json").read_text())
    meta["env_config"]["layouts"] = []  # the index 0 now names no layout
    (tmp_path / "ds" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="layout_index"):
        load_dataset(tmp_path / "ds")


def test_the_pointmaze_recipe_collects_the_medium_maze():
    from adajepa_mini.recipes import RecipeRun, get_recipe

    cfg = get_recipe("pointmaze").collect_config("d", 0)
    assert (cfg.env, cfg.maze, cfg.trajectories, cfg.steps, cfg.shapes) == ("pointmaze", "medium", 1000, 100, ("T",))
    cfg.validate()
    RecipeRun(name="pointmaze", root="nowhere").validate()
