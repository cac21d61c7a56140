"""Offline data: collection, atomic storage, windows and the goal sampler."""
import json

import numpy as np
import pytest

from adajepa_mini import data as D
from adajepa_mini.cli import main as cli_main
from adajepa_mini.envs import PushObjEnv, wrap_angle


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "pushobj"
    cfg = D.CollectConfig(out=str(out), shapes=("T", "L"), trajectories=24, steps=40, seed=7, test_fraction=0.25)
    D.collect(cfg, progress=False)
    return D.load_dataset(out)


def test_collect_load_round_trip(dataset):
    meta, train, test = dataset.meta, dataset["train"], dataset["test"]
    assert meta["env_config"] == {"image_size": 64, "shapes": ["T", "L"], "contact_friction": 0.0, "inertia": "true"}
    assert meta["config"]["seed"] == 7 and meta["version"] == D.VERSION
    assert len(train) == 18 and len(test) <= 6
    assert train.states.shape == (18, 41, 7) and train.actions.shape == (18, 40, 2)
    assert train.frames.shape == (18, 41, 64, 64, 3) and train.frames.dtype == np.uint8
    assert all(c.sum() > 0 for c in test.contacts)               # test trajectories touch the block
    assert set(train.shapes) == {"T", "L"}
    # frames are the clean renders of the recorded states
    env = PushObjEnv(train.shapes[3])
    np.testing.assert_array_equal(env.render_state(train.states[3, 17]), train.frames[3, 17])
    assert 0.0 <= meta["summary"]["contact_fraction"] <= 1.0


def test_policy_pushes_the_block_in_most_trajectories(dataset):
    s = dataset.meta["summary"]
    assert s["contact_fraction"] >= 0.5
    assert 0.05 < s["action_std"][0] < 0.4          # the reference data's scale is about 0.2


def test_same_seed_same_data(tmp_path, dataset):
    out = tmp_path / "again"
    D.collect(D.CollectConfig(out=str(out), shapes=("T", "L"), trajectories=24, steps=40, seed=7,
                              test_fraction=0.25), progress=False)
    again = D.load_dataset(out)
    for split in D.SPLITS:
        for name in D.ARRAYS:
            np.testing.assert_array_equal(getattr(again[split], name), getattr(dataset[split], name))
    D.collect(D.CollectConfig(out=str(tmp_path / "other"), shapes=("T", "L"), trajectories=24, steps=40,
                              seed=8, test_fraction=0.25), progress=False)
    assert not np.array_equal(D.load_dataset(tmp_path / "other")["train"].states, again["train"].states)


def test_windows_have_frameskip_and_concatenated_actions(dataset):
    split = dataset["train"]
    w = D.WindowDataset(split)
    assert len(w) == len(split) * (41 - 15)
    item = w[5]
    assert item["pixels"].shape == (4, 64, 64, 3) and item["proprio"].shape == (4, 4)
    assert item["actions"].shape == (3, 10)
    traj, t = w.index[5]
    for k in range(4):
        np.testing.assert_array_equal(item["state"][k].numpy(), split.states[traj, t + 5 * k])
        np.testing.assert_array_equal(item["pixels"][k].numpy(), split.frames[traj, t + 5 * k])
    for k in range(3):
        np.testing.assert_array_equal(item["actions"][k].numpy(), split.actions[traj, t + 5 * k: t + 5 * k + 5].reshape(10))
    np.testing.assert_array_equal(item["proprio"][:, :2].numpy(), split.states[traj, t:t + 16:5, :2].astype(np.float32))


def test_normalised_windows_use_training_stats(dataset):
    stats = dataset.stats
    assert len(stats["action_mean"]) == 10 and len(stats["proprio_std"]) == 4
    w = D.WindowDataset(dataset["train"], stats, normalize=True)
    b = w.batch(np.arange(len(w)))
    assert abs(float(b["actions"].mean())) < 0.2 and 0.7 < float(b["actions"].std()) < 1.3
    assert abs(float(b["proprio"][..., :2].mean())) < 0.3


def test_goal_sampler_is_reproducible_and_25_steps_ahead(dataset):
    test = dataset["test"]
    g1 = D.sample_goals(test, 6, seed=0)
    g2 = D.sample_goals(test, 6, seed=0)
    g3 = D.sample_goals(test, 6, seed=1)
    assert [(g.traj, g.t) for g in g1] == [(g.traj, g.t) for g in g2] != [(g.traj, g.t) for g in g3]
    for g in g1:
        np.testing.assert_array_equal(g.start_state, test.states[g.traj, g.t])
        np.testing.assert_array_equal(g.goal_state, test.states[g.traj, g.t + 25])
        np.testing.assert_array_equal(g.goal_pixels, test.frames[g.traj, g.t + 25])
    moving = D.sample_goals(test, 6, seed=0, min_block_move=5.0)
    for g in moving:
        assert np.linalg.norm(g.goal_state[2:4] - g.start_state[2:4]) >= 5.0
    with pytest.raises(ValueError, match="valid shapes"):
        D.sample_goals(test, 3, seed=0, shape="Q")


def test_goal_filters_are_deterministic_and_every_goal_passes_both_thresholds(dataset):
    test = dataset["test"]
    pool = D.goal_pool_stats(test, offset=10)
    move, turn = pool["block_move_px_median"], pool["block_turn_rad_median"]  # about half pass each
    both = D.sample_goals(test, 4, seed=5, offset=10, min_block_move=move, min_block_turn=turn)
    assert [(g.traj, g.t) for g in both] == [(g.traj, g.t) for g in
                                             D.sample_goals(test, 4, seed=5, offset=10, min_block_move=move,
                                                            min_block_turn=turn)]
    for g in both:
        assert np.linalg.norm(g.goal_state[2:4] - g.start_state[2:4]) >= move
        assert abs(wrap_angle(g.goal_state[4] - g.start_state[4])) >= turn
    cand, d, a = D.goal_candidates(test, 10, min_block_move=move, min_block_turn=turn)
    assert {(g.traj, g.t) for g in both} <= set(map(tuple, cand.tolist()))
    assert len(set(map(tuple, cand.tolist()))) == len(cand) and (d >= move).all() and (a >= turn).all()
    # the same segments as one filter at a time, intersected (each filter narrows the pool)
    only_move = set(map(tuple, D.goal_candidates(test, 10, min_block_move=move)[0].tolist()))
    only_turn = set(map(tuple, D.goal_candidates(test, 10, min_block_turn=turn)[0].tolist()))
    assert set(map(tuple, cand.tolist())) == only_move & only_turn
    assert len(only_move & only_turn) < min(len(only_move), len(only_turn)) < pool["candidates"]
    stats = D.goal_pool_stats(test, offset=10, min_block_move=move, min_block_turn=turn)
    assert stats["candidates"] == len(cand) and stats["trajectories"] == len(set(cand[:, 0].tolist()))
    assert stats["block_move_px_median"] >= move and stats["block_turn_rad_median"] >= turn


def test_goal_filters_refuse_bad_values_and_too_few_goals(dataset):
    test = dataset["test"]
    for kw, match in [({"min_block_move": -1.0}, "min_block_move"), ({"min_block_turn": 4.0}, "min_block_turn"),
                      ({"min_block_move": float("nan")}, "min_block_move"), ({"min_block_turn": True}, "min_block_turn")]:
        with pytest.raises(ValueError, match=match):
            D.sample_goals(test, 3, seed=0, **kw)
    turn = D.goal_pool_stats(test, offset=10)["block_turn_rad_median"]
    left = D.goal_pool_stats(test, offset=10, min_block_turn=turn)["candidates"]
    assert 0 < left < len(D.goal_candidates(test, 10)[0])
    with pytest.raises(D.TooFewGoals, match=f"leaves {left} start/goal pairs.*fewer than the {left + 1} episodes"):
        D.sample_goals(test, left + 1, seed=0, offset=10, min_block_turn=turn)
    # exactly the pool: every candidate once (drawn without replacement)
    assert len({(g.traj, g.t) for g in D.sample_goals(test, left, seed=0, offset=10, min_block_turn=turn)}) == left
    with pytest.raises(D.TooFewGoals, match="leaves 0 start/goal pairs"):
        D.sample_goals(test, 1, seed=0, offset=10, min_block_turn=3.0)


def test_evaluation_goal_filters_reach_the_problems_and_name_the_option(dataset, tmp_path):
    from adajepa_mini.evaluation import EvalConfig, goal_statistics, make_problems

    src = str(dataset.path)
    cfg = EvalConfig(checkpoint="x", shape="T", episodes=3, seeds=(1, 2), goal_offset=10, goal_min_block_move=5.0,
                     goal_min_block_turn=0.1).validate()
    physics = {"contact_friction": 0.0, "inertia": "true"}  # no checkpoint to read it from
    problems = make_problems(cfg, src, physics=physics)
    assert len(problems) == 6
    stats = goal_statistics(problems)
    assert stats["block_move_px_p90"] >= 5.0 and all(
        abs(wrap_angle(p.goal.goal_state[4] - p.goal.start_state[4])) >= 0.1 for p in problems)
    with pytest.raises(D.TooFewGoals, match="^goal_min_block_turn: .*fewer than the 1000 episodes"):
        make_problems(EvalConfig(checkpoint="x", shape="T", episodes=1000, goal_min_block_turn=0.1), src, physics)


def test_interrupted_write_leaves_no_loadable_dataset(tmp_path, monkeypatch, dataset):
    out = tmp_path / "broken"
    real_save, calls = np.save, []

    def failing_save(path, arr, *a, **k):
        calls.append(path)
        if len(calls) == 3:
            raise KeyboardInterrupt("simulated interruption")
        return real_save(path, arr, *a, **k)

    monkeypatch.setattr(D.np, "save", failing_save)
    with pytest.raises(KeyboardInterrupt):
        D.collect(D.CollectConfig(out=str(out), trajectories=4, steps=20, test_fraction=0.0), progress=False)
    assert not out.exists() and not list(tmp_path.glob(".broken*"))
    with pytest.raises(D.DatasetError, match="not a directory"):
        D.load_dataset(out)
    # an existing dataset survives a failed overwrite untouched
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        D.collect(D.CollectConfig(out=str(dataset.path), trajectories=4, steps=20, test_fraction=0.0, overwrite=True), progress=False)
    monkeypatch.setattr(D.np, "save", real_save)
    assert len(D.load_dataset(dataset.path)["train"]) == 18


def test_partial_or_corrupt_dataset_raises_clear_error(tmp_path, dataset):
    import shutil
    bad = tmp_path / "copy"
    shutil.copytree(dataset.path, bad)
    (bad / "train_frames.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(D.DatasetError, match="train_frames.npy is missing or corrupt"):
        D.load_dataset(bad)
    (bad / "meta.json").unlink()
    with pytest.raises(D.DatasetError, match="no meta.json"):
        D.load_dataset(bad)
    (bad / "meta.json").write_text("{not json")
    with pytest.raises(D.DatasetError, match="corrupt"):
        D.load_dataset(bad)


def test_existing_output_is_not_overwritten_by_default(tmp_path):
    out = tmp_path / "d"
    assert cli_main(["collect", "--trajectories", "2", "--steps", "20", "--test-fraction", "0", "--out", str(out), "--quiet"]) == 0
    before = (out / "meta.json").read_text()
    assert cli_main(["collect", "--trajectories", "3", "--steps", "20", "--test-fraction", "0", "--out", str(out), "--quiet"]) == 2
    assert (out / "meta.json").read_text() == before
    assert json.loads(before)["summary"]["trajectories"] == 2


def test_cli_rejects_unknown_env_and_shape(tmp_path, capsys):
    assert cli_main(["collect", "--env", "atari", "--out", str(tmp_path / "x")]) == 2
    assert "valid envs: pushobj" in capsys.readouterr().err
    assert cli_main(["collect", "--shapes", "T,Q", "--out", str(tmp_path / "x")]) == 2
    assert "valid shapes" in capsys.readouterr().err


def test_states_only_split_gives_the_same_goals(dataset, tmp_path):
    D.save_states_split(dataset["test"], tmp_path / "test.npz")
    light = D.load_goal_split(tmp_path / "test.npz")
    assert light.frames is None
    for a, b in zip(D.sample_goals(light, 4, seed=2), D.sample_goals(dataset["test"], 4, seed=2)):
        assert (a.traj, a.t) == (b.traj, b.t)
        np.testing.assert_array_equal(a.goal_pixels, b.goal_pixels)   # re-rendered == recorded frame
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(D.DatasetError, match="not a states split"):
        D.load_goal_split(tmp_path / "bad.npz")


def test_concatenated_splits_serve_goals_of_every_shape(dataset, tmp_path):
    other = D.collect(D.CollectConfig(out=str(tmp_path / "unseen"), shapes=("I",), trajectories=4, steps=40, seed=8,
                                      test_fraction=0.5), progress=False)
    unseen = D.load_dataset(other)["test"]
    both = D.concat_splits([dataset["test"], unseen])
    assert both.shapes == dataset["test"].shapes + unseen.shapes and both.frames is None
    np.testing.assert_array_equal(both.states[len(dataset["test"]):], unseen.states)
    D.save_states_split(both, tmp_path / "both.npz")
    light = D.load_goal_split(tmp_path / "both.npz")
    assert {g.shape for g in D.sample_goals(light, 3, seed=0, shape="I")} == {"I"}
    assert {g.shape for g in D.sample_goals(light, 3, seed=0, shape="L")} == {"L"}
    with pytest.raises(ValueError, match="equal length"):
        D.concat_splits([dataset["test"], D.Split(states=np.zeros((1, 5, 7)), actions=np.zeros((1, 4, 2)),
                                                  frames=None, contacts=np.zeros((1, 4)), shapes=["T"])])


def test_atomic_writes_use_normal_permissions_and_round_floats(tmp_path):
    import json
    import os
    import stat

    from adajepa_mini.storage import atomic_directory, atomic_write_json
    mask = os.umask(0o022)
    try:
        atomic_write_json(tmp_path / "r.json", {"x": [1 / 3, 2.0, 7], "y": {"z": 123456.789}}, digits=4)
        with atomic_directory(tmp_path / "d") as d:
            (d / "f").write_text("ok")
    finally:
        os.umask(mask)
    assert stat.S_IMODE(os.stat(tmp_path / "r.json").st_mode) == 0o644
    assert stat.S_IMODE(os.stat(tmp_path / "d").st_mode) == 0o755
    assert json.loads((tmp_path / "r.json").read_text()) == {"x": [0.3333, 2.0, 7], "y": {"z": 123500.0}}
