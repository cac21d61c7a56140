"""The adaptation diagnostic: frozen scores are the model's own errors, the adapter never sees the chunk it is
scored on, pretrained weights stay untouched, shifts change the replayed pixels (PointMaze: dynamics shifts the
replayed states), bad names and values list the choices."""
import json

import numpy as np
import pytest
import torch

from adajepa_mini.adaptation import AdaptConfig, Adapter
from adajepa_mini.checkpoint import save_checkpoint
from adajepa_mini.diagnostic import (DiagnosticConfig, build_configs, main, make_maze_replay, make_replay,
                                     next_chunk_errors, run_diagnostic)

K, H = 3, 2  # adapted chunks, rollout horizon: 5 of the tiny world's 8 chunks per trajectory
HUGE = dict(pred_lr=0.05, enc_lr=0.05, gate=0.0)  # every update visibly moves the scores


@pytest.fixture(scope="module")
def world(tmp_path_factory, tiny_world):
    root = tmp_path_factory.mktemp("diag")
    ds, model = tiny_world(root)
    return root, ds["test"], model


@pytest.fixture(scope="module")
def replay(world):
    _, split, model = world
    return make_replay(split, "T", 4, K + H, seed=100, shift="snp5", image_size=model.cfg.image_size)


def test_frozen_scores_are_the_models_own_teacher_forced_and_rollout_errors(world, replay):
    _, _, model = world
    r = run_diagnostic(model, replay, {"frozen adapter": AdaptConfig(preset="frozen"),
                                       "losses only": AdaptConfig(steps=0, gate=0.0)}, K, H)
    frozen = r["methods"]["frozen"]
    with torch.no_grad():
        z = model.encode(torch.from_numpy(replay.pixels), torch.from_numpy(replay.proprio))
        a = model.normalize_actions(torch.from_numpy(replay.actions))
        for k in range(K + 1):
            lo = max(0, k - model.cfg.history + 1)
            one = model.predict(z[:, lo:k + 1], a[:, lo:k + 1])[:, -1]  # teacher-forced, full-window predict
            expect = float(((one - z[:, k + 1]) ** 2).mean())
            assert frozen["one_step"]["frozen"][k] == pytest.approx(expect, rel=1e-4, abs=1e-7)
            roll = model.rollout(z[:, lo:k + 1], a[:, lo:k], a[:, k:k + H])[:, 1:]
            assert frozen["rollout"]["frozen"][k] == pytest.approx(float(((roll - z[:, k + 1:k + H + 1]) ** 2).mean()),
                                                                   rel=1e-4, abs=1e-7)
    assert frozen["one_step"]["own"] == frozen["one_step"]["frozen"]  # one encoder: one space
    for name in ("frozen adapter", "losses only"):  # weights that never move score exactly like frozen
        for metric in ("one_step", "rollout"):
            for s in r["spaces"]:
                np.testing.assert_allclose(r["methods"][name][metric][s], frozen[metric][s], rtol=1e-5, atol=1e-8)
    assert r["methods"]["losses only"]["param_change"] == [0.0] * K


def test_the_adapter_is_scored_on_a_chunk_it_has_not_seen(world, replay):
    _, _, model = world
    cfg = AdaptConfig(**HUGE)
    r = run_diagnostic(model, replay, {"huge": cfg}, K, H)["methods"]["huge"]
    refs = {"frozen": model.encode(torch.from_numpy(replay.pixels), torch.from_numpy(replay.proprio)).detach()}
    ids = list(range(len(replay.pixels)))
    for k in (1, K):
        honest, leaky = Adapter(model, len(ids), cfg), Adapter(model, len(ids), cfg)
        for j in range(k):
            honest.observe(ids, replay.transitions(j, model.normalize_actions))
        for j in range(k + 1):  # this one has also adapted on the scored chunk k
            leaky.observe(ids, replay.transitions(j, model.normalize_actions))
        score = lambda ad: float(next_chunk_errors(ad.model_for(ids), replay, k, H, refs, model.cfg.history)  # noqa: E731
                                 ["frozen"][:, 0].mean())
        assert r["one_step"]["frozen"][k] == pytest.approx(score(honest), rel=1e-5)
        assert abs(score(leaky) - score(honest)) > 1e-3 * score(honest)  # seeing chunk k would change the score
    assert r["one_step"]["frozen"][0] == pytest.approx(run_diagnostic(model, replay, {}, K, H)["methods"]["frozen"]
                                                       ["one_step"]["frozen"][0], rel=1e-5)


def test_later_chunks_do_not_change_earlier_updates_and_reruns_repeat(world, replay):
    _, _, model = world
    other = make_replay(world[1], "T", 4, K + H, seed=100, shift="snp5", image_size=model.cfg.image_size)
    j = 2  # from chunk j on, the trajectories continue differently
    other.pixels[:, j + 1:] = replay.pixels[::-1, j + 1:]
    other.actions[:, j:] = replay.actions[::-1, j:]
    cfg = {"huge": AdaptConfig(**HUGE)}
    a, b, again = (run_diagnostic(model, rp, cfg, K, H)["methods"]["huge"] for rp in (replay, other, replay))
    assert a["param_change"][:j] == b["param_change"][:j] and a["loss_after"][:j] == b["loss_after"][:j]
    assert a["param_change"][j] != b["param_change"][j]
    assert {k: v for k, v in again.items() if k != "seconds"} == {k: v for k, v in a.items() if k != "seconds"}


def test_pretrained_weights_stay_bit_identical(world, replay):
    _, _, model = world
    before = {k: v.clone() for k, v in model.state_dict().items()}
    r = run_diagnostic(model, replay, {"huge": AdaptConfig(**HUGE), "enc": AdaptConfig(preset="predlast+encfirst",
                                                                                         **HUGE)}, K, H)
    assert r["methods"]["huge"]["param_change"][-1] > 0
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())


def test_a_shift_changes_the_replayed_pixels_deterministically(world, replay):
    _, split, model = world
    clean = make_replay(split, "T", 4, K + H, seed=100, image_size=model.cfg.image_size)
    assert clean.clean is None and replay.trajectories == clean.trajectories
    assert not np.array_equal(replay.pixels, clean.pixels)
    np.testing.assert_array_equal(replay.clean, clean.pixels)  # the clean render is the unshifted replay
    again = make_replay(split, "T", 4, K + H, seed=100, shift="snp5", image_size=model.cfg.image_size)
    np.testing.assert_array_equal(again.pixels, replay.pixels)
    dark = make_replay(split, "T", 4, K + H, seed=100, shift="dark", image_size=model.cfg.image_size)
    assert dark.pixels.mean() < 0.6 * clean.pixels.mean()


def test_a_shape_without_stored_trajectories_is_recorded_fresh(world):
    _, split, model = world
    rp = make_replay(split, "I", 2, K + H, seed=101, image_size=model.cfg.image_size)
    assert rp.source == "recorded" and rp.pixels.shape[:2] == (2, K + H + 1)
    again = make_replay(split, "I", 2, K + H, seed=101, image_size=model.cfg.image_size)
    np.testing.assert_array_equal(rp.pixels, again.pixels)
    np.testing.assert_array_equal(rp.actions, again.actions)


def test_bad_names_list_the_valid_choices(world, capsys):
    with pytest.raises(ValueError, match=r"valid .*presets: .*predlast\+enclast"):
        build_configs(["predlast+nothing"], AdaptConfig(), {}, [])
    with pytest.raises(ValueError, match="KEY one of lr_scale"):
        build_configs(["predlast+enclast"], AdaptConfig(), {}, ["predlast+enclast colour=red"])
    with pytest.raises(ValueError, match="valid shapes"):
        DiagnosticConfig(shape="hexagon").validate()
    assert main(["--configs", "nope", "--checkpoint", "x.pt"]) == 2
    assert "valid adaptation presets: predlast+enclast" in capsys.readouterr().err


def test_command_line_writes_json_table_and_figure(world, tmp_path):
    root, _, model = world
    save_checkpoint(tmp_path / "m.pt", model, dataset={"path": str(root / "data")})
    out = tmp_path / "diag.json"
    code = main(["--checkpoint", str(tmp_path / "m.pt"), "--shape", "T", "--shift", "dark", "--trajectories", "3",
                 "--chunks", "2", "--horizon", "2", "--configs", "frozen,predlast+encfrozen", "--grid", "lr_scale=0.1,1",
                 "--variant", "predlast+encfrozen optimizer=sgd", "--quiet"])
    assert code == 0
    code = main(["--checkpoint", str(tmp_path / "m.pt"), "--trajectories", "3", "--chunks", "2", "--horizon", "2",
                 "--configs", "predlast+encfrozen", "--out", str(out), "--quiet"])
    r = json.loads(out.read_text())
    assert code == 0 and set(r["methods"]) == {"frozen", "predlast+encfrozen"}
    assert r["methods"]["predlast+encfrozen"]["adapt"]["gate"] == 0.0  # the paper's loop unless told otherwise
    assert out.with_suffix(".md").read_text().count("| predlast+encfrozen |") == 3
    assert out.with_suffix(".png").stat().st_size > 1000


# ------------------------------------------------------------------------------------------- PointMaze
@pytest.fixture(scope="module")
def maze_world(tmp_path_factory, tiny_maze_world):
    root = tmp_path_factory.mktemp("mazediag")
    ds, model = tiny_maze_world(root)
    save_checkpoint(root / "m.pt", model, dataset={"path": str(root / "data"), **ds.meta["env_config"]})
    return root, model


def test_shifted_dynamics_change_the_replayed_states_as_physics_says(maze_world):
    _, model = maze_world
    n = K + H
    clean, damped, light = (make_maze_replay("medium", 3, n, seed=100, image_size=model.cfg.image_size, **kw)
                            for kw in ({}, {"damping_scale": 20.0}, {"mass_scale": 0.2}))
    np.testing.assert_array_equal(damped.actions, clean.actions)  # same policy draws, same start
    np.testing.assert_array_equal(damped.proprio[:, 0], clean.proprio[:, 0])
    assert not np.array_equal(damped.pixels[:, 1:], clean.pixels[:, 1:])
    speed = {name: float(np.abs(r.proprio[:, 1:, 2:]).mean()) for name, r in
             (("clean", clean), ("damped", damped), ("light", light))}
    # damping slows the ball, a low mass speeds it up (measured 1.3 / 2.3 / 4.3 over these 15 steps)
    assert speed["damped"] < 0.7 * speed["clean"] and speed["light"] > 1.5 * speed["clean"]
    again = make_maze_replay("medium", 3, n, seed=100, damping_scale=20.0, image_size=model.cfg.image_size)
    np.testing.assert_array_equal(again.pixels, damped.pixels)
    heldout = make_maze_replay("heldout", 5, n, seed=100, image_size=model.cfg.image_size)
    assert len({r.tobytes() for r in heldout.pixels[:, 0]}) == 5 and heldout.clean is None  # one per layout


def test_pointmaze_diagnostic_runs_on_the_tiny_maze_world(maze_world, tmp_path):
    root, _ = maze_world
    out = tmp_path / "maze.json"
    code = main(["--checkpoint", str(root / "m.pt"), "--env", "pointmaze", "--damping-scale", "20", "--trajectories",
                 "3", "--chunks", str(K), "--horizon", str(H), "--configs", "predlast+enclast",
                 "--variant", "predhead+encfrozen optimizer=sgd pred_lr=0.1", "--out", str(out), "--quiet"])
    r = json.loads(out.read_text())
    assert code == 0 and r["source"] == "recorded" and r["spaces"] == ["frozen", "own", "normalised"]
    assert "PointMaze medium / damping 20" in r["setting"] and r["config"]["damping_scale"] == 20.0
    assert set(r["methods"]) == {"frozen", "predlast+enclast", "predhead+encfrozen optimizer=sgd pred_lr=0.1"}
    assert all(r["methods"][m]["param_change"][-1] > 0 for m in r["methods"] if m != "frozen")
    assert out.with_suffix(".png").stat().st_size > 1000


def test_bad_pointmaze_options_are_refused(maze_world, capsys):
    root, _ = maze_world
    for bad, match in ((dict(damping_scale=101.0), r"damping_scale .*\[0, 100\], got 101"),
                       (dict(mass_scale=0.0), r"mass_scale.*0\.1"), (dict(maze="diverse"), "valid mazes: medium, heldout"),
                       (dict(shift="dark"), "shift='dark' has no effect with env 'pointmaze'")):
        with pytest.raises(ValueError, match=match):
            DiagnosticConfig(env="pointmaze", **bad).validate()
    with pytest.raises(ValueError, match="mass_scale=0.2 has no effect with env 'pushobj'"):
        DiagnosticConfig(mass_scale=0.2).validate()
    with pytest.raises(ValueError, match="valid envs: pushobj, pointmaze"):
        DiagnosticConfig(env="maze").validate()
    assert main(["--checkpoint", str(root / "m.pt"), "--shape", "T", "--quiet"]) == 2  # a maze model on PushObj
    assert "trained on pointmaze data, not pushobj" in capsys.readouterr().err
