"""Training: loss goes down without collapse, checkpoints round-trip, errors are clear, decoder beats the mean."""
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from adajepa_mini.checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint
from adajepa_mini.cli import main as cli_main
from adajepa_mini.data import CollectConfig, WindowDataset, collect, load_dataset
from adajepa_mini.decoder import load_decoder, train_decoder
from adajepa_mini.envs import PushObjEnv
from adajepa_mini.envs.pushobj import BLOCK_COLOUR
from adajepa_mini.model import MODEL_PRESETS, WorldModel
from adajepa_mini.objectives import block_moments
from adajepa_mini.probe import SHAPE_PROBE_TARGETS, pose_targets, shape_probe
from adajepa_mini.train import TrainConfig, best_record, lr_factor, train, validate


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    collect(CollectConfig(out=str(root / "data"), shapes=("T",), trajectories=40, steps=40, seed=0,
                          test_fraction=0.2), progress=False)
    cfg = TrainConfig(data=str(root / "data"), out=str(root / "run"), epochs=8, preset="tiny", batch_size=32,
                      val_windows=128, log_every=10)
    metrics = train(cfg, progress=False)
    return root, cfg, metrics


def test_training_lowers_validation_loss_without_collapse(run):
    root, cfg, metrics = run
    ds = load_dataset(cfg.data)
    torch.manual_seed(cfg.seed)
    fresh = WorldModel(replace(MODEL_PRESETS["tiny"]))
    s = ds.stats
    fresh.set_normalization(s["proprio_mean"], s["proprio_std"], s["action_mean"], s["action_std"])
    before = validate(fresh, WindowDataset(ds["test"]), WindowDataset(ds["test"], history=5), 128)
    after = metrics["epochs"][-1]
    assert metrics["steps"] >= 200
    assert after["val_pred"] < 0.7 * before["val_pred"]
    assert after["latent_std_mean"] > 0.3 and after["latent_std_min"] > 0.05   # no collapse
    assert set(metrics["probe_r2"]["z"]) == {"block_x", "block_y", "block_cos", "block_sin", "agent_x", "agent_y"}
    assert metrics["probe_r2"]["z"]["agent_x"] > 0.5       # proprio carries the agent position
    saved = json.loads((root / "run" / "metrics.json").read_text())
    assert saved["steps"] == metrics["steps"] and (root / "run" / "loss.png").stat().st_size > 5000


def test_checkpoint_round_trip_is_exact(run, tmp_path):
    root, cfg, metrics = run
    model, payload = load_checkpoint(root / "run" / "model.pt", expect=MODEL_PRESETS["tiny"])
    assert payload["step"] == metrics["best_step"] and payload["normalization"]["action_mean"]
    save_checkpoint(tmp_path / "copy.pt", model, note="x")
    again, p2 = load_checkpoint(tmp_path / "copy.pt")
    for (k, a), (_, b) in zip(model.state_dict().items(), again.state_dict().items()):
        assert torch.equal(a, b), k
    assert p2["note"] == "x"
    torch.testing.assert_close(model.action_std, torch.tensor(payload["normalization"]["action_std"]))


def test_mismatched_or_corrupt_checkpoint_raises_clear_error(run, tmp_path):
    root, cfg, _ = run
    ckpt = root / "run" / "model.pt"
    with pytest.raises(CheckpointError, match="another model config: .*depth"):
        load_checkpoint(ckpt, expect=MODEL_PRESETS["default"])
    bad = tmp_path / "bad.pt"
    bad.write_bytes(ckpt.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="corrupt"):
        read_checkpoint(bad)
    with pytest.raises(CheckpointError, match="does not exist"):
        read_checkpoint(tmp_path / "missing.pt")
    torch.save({"something": 1}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not an adajepa-mini checkpoint"):
        read_checkpoint(tmp_path / "foreign.pt")
    # resuming with another model preset is refused before any training
    with pytest.raises(CheckpointError, match="cannot resume"):
        train(replace(cfg, out=str(tmp_path / "r"), resume=str(ckpt), preset="default", epochs=1), progress=False)


def test_resume_continues_from_the_checkpoint(run, tmp_path):
    root, cfg, metrics = run
    m2 = train(replace(cfg, out=str(tmp_path / "resumed"), resume=str(root / "run" / "last.pt"), epochs=cfg.epochs + 1,
                       probe=False), progress=False)
    assert m2["steps"] > metrics["steps"] and len(m2["epochs"]) == len(metrics["epochs"]) + 1
    with pytest.raises(ValueError, match="already at step"):
        train(replace(cfg, out=str(tmp_path / "again"), resume=str(root / "run" / "last.pt")), progress=False)


def test_model_pt_holds_the_best_validation_epoch(run, tmp_path):
    root, cfg, metrics = run
    scores = [r["score"] for r in metrics["epochs"]]
    best = metrics["epochs"][scores.index(min(scores))]
    assert metrics["best_epoch"] == best["epoch"] and metrics["best_step"] == best["step"]
    assert best_record(metrics) == best
    assert best_record({"epochs": [{"epoch": 1, "score": 0.1}, {"epoch": 2, "score": 0.3}], "best_epoch": 1}) == \
        {"epoch": 1, "score": 0.1}                                      # not the last epoch's record
    payload = read_checkpoint(root / "run" / "model.pt")
    assert payload["step"] == best["step"] and payload["optimizer"] is None
    last = read_checkpoint(root / "run" / "last.pt")
    assert last["step"] == metrics["steps"] and last["optimizer"] is not None
    with pytest.raises(CheckpointError, match="no optimizer state"):
        train(replace(cfg, out=str(tmp_path / "r"), resume=str(root / "run" / "model.pt")), progress=False)


def test_cosine_schedule_warms_up_and_decays():
    cfg = TrainConfig(data="", out="", warmup_steps=100, min_lr_ratio=0.05)
    assert lr_factor(cfg, 0, 0.0) == pytest.approx(0.01)
    assert lr_factor(cfg, 99, 0.01) == pytest.approx(1.0, abs=1e-3)
    assert lr_factor(cfg, 500, 0.5) == pytest.approx(0.525)
    assert lr_factor(cfg, 1000, 1.0) == pytest.approx(0.05)
    assert lr_factor(replace(cfg, lr_schedule="constant"), 1000, 1.0) == 1.0
    assert lr_factor(cfg, 9, 0.1, warmup=10) == pytest.approx(0.05 + 0.95 * 0.5 * (1 + math.cos(0.1 * math.pi)))
    with pytest.raises(ValueError, match="valid lr schedules: cosine, constant"):
        replace(cfg, lr_schedule="step").validate()


def test_steps_fix_the_run_length(run, tmp_path):
    root, cfg, _ = run
    m = train(replace(cfg, out=str(tmp_path / "s"), epochs=None, steps=7, probe=False), progress=False)
    assert m["steps"] == 7 and len(m["epochs"]) == 1 and m["epochs"][0]["step"] == 7


def test_reconstruction_term_trains_a_decoder_that_resumes(run, tmp_path):
    root, cfg, _ = run
    rc = replace(cfg, out=str(tmp_path / "rec"), epochs=None, steps=20, reconstruction_weight=1.0, probe=False,
                 log_every=5)
    m = train(rc, progress=False)
    log = m["train_log"]
    assert all(r["loss"] > r["pred"] + 0.5 * r["reconstruction"] for r in log)   # the term is in the loss
    assert log[-1]["reconstruction"] < log[0]["reconstruction"]
    last = read_checkpoint(tmp_path / "rec" / "last.pt")
    assert last["aux_decoder"] and "aux_decoder" not in read_checkpoint(tmp_path / "rec" / "model.pt")
    m2 = train(replace(rc, out=str(tmp_path / "rec2"), steps=30, resume=str(tmp_path / "rec" / "last.pt")),
               progress=False)
    assert m2["steps"] == 30


def test_block_moments_follow_the_silhouette():
    frame = torch.full((1, 64, 64, 3), 255, dtype=torch.uint8)
    wide = frame.clone()
    wide[0, 30:34, 16:48] = torch.tensor(BLOCK_COLOUR, dtype=torch.uint8)    # a 32 x 4 px bar
    tall = wide.transpose(1, 2).clone()                                       # the same bar turned 90 degrees
    mw, mt = block_moments(wide)[0], block_moments(tall)[0]
    assert mw[:2].tolist() == pytest.approx([0.5, 0.5]) and mt[:2].tolist() == pytest.approx([0.5, 0.5])
    assert mw[2] == pytest.approx((32 ** 2 - 1) / 12 / 64 ** 2, rel=1e-4)    # mu20 of a uniform 32 px run
    assert mw[2] == pytest.approx(mt[4]) and mw[4] == pytest.approx(mt[2]) and mw[2] > 10 * mw[4]
    # a bump at one end makes the third moments non-zero, and mirroring the shape flips their sign
    notched = wide.clone()
    notched[0, 34:38, 40:48] = torch.tensor(BLOCK_COLOUR, dtype=torch.uint8)
    assert block_moments(notched)[0, 5] < 0 < block_moments(notched.flip(2))[0, 5]    # mu30
    assert block_moments(frame)[0].abs().max() <= 1.0                          # no block: finite, no NaN


def test_fourth_moments_see_the_angle_of_a_plus():
    env = PushObjEnv(shape="+", image_size=64)
    frames = [env.render_state(np.array([100, 100, 256, 256, a, 0, 0.0]), clean=True) for a in (0, math.pi / 4)]
    m = block_moments(torch.from_numpy(np.stack(frames)), order=4)
    assert m.shape == (2, 2 + 3 + 4 + 5)
    mu20, mu22 = m[:, 2], m[:, 11]
    assert abs(mu20[1] / mu20[0] - 1) < 0.05          # 2nd moments: round whatever the angle
    assert mu22[1] > 2 * mu22[0]                      # 4th: a + turned by 45 degrees looks different
    with pytest.raises(ValueError, match=r"one of \(2, 3, 4\)"):
        block_moments(torch.from_numpy(np.stack(frames)), order=5)


def test_shape_term_is_in_the_loss_and_resumes(run, tmp_path):
    root, cfg, _ = run
    sc = replace(cfg, out=str(tmp_path / "shape"), epochs=None, steps=20, shape_weight=1.0, shape_order=4,
                 probe=False, log_every=5)
    m = train(sc, progress=False)
    log = m["train_log"]
    assert all(r["loss"] > r["pred"] + 0.5 * r["shape"] for r in log)
    assert log[-1]["shape"] < log[0]["shape"]
    last = read_checkpoint(tmp_path / "shape" / "last.pt")
    assert set(last["aux_shape"]) == {"mean", "std", "linear.weight", "linear.bias"}
    assert last["aux_shape"]["linear.weight"].shape[0] == 14      # centroid + 12 moments of orders 2-4
    m2 = train(replace(sc, out=str(tmp_path / "shape2"), steps=30, resume=str(tmp_path / "shape" / "last.pt")),
               progress=False)
    assert m2["steps"] == 30
    with pytest.raises(ValueError, match=r"shape_weight must be a finite number in \[0, 1000\]"):
        train(replace(sc, shape_weight=-1.0), progress=False)
    with pytest.raises(ValueError, match="shape_order must be one of"):
        train(replace(sc, shape_order=1), progress=False)


def test_pose_targets_respect_the_shape_symmetry():
    s = np.zeros((3, 7))
    s[:, 4] = [0.3, 0.3 + math.pi, 0.3 + math.pi / 2]
    z, plus, t = pose_targets(s, 2), pose_targets(s, 4), pose_targets(s, 1)
    np.testing.assert_allclose(z[0], z[1], atol=1e-12)            # a Z turned by pi looks the same
    assert np.abs(z[0] - z[2]).max() > 1                          # ... but not turned by pi / 2
    np.testing.assert_allclose(plus[0], plus[2], atol=1e-12)      # a + turned by pi / 2 looks the same
    assert np.abs(t[0] - t[1]).max() > 1                          # a T does not


def test_shape_probe_scores_each_shape_with_its_symmetry(tmp_path):
    collect(CollectConfig(out=str(tmp_path / "d"), shapes=("T", "Z"), trajectories=12, steps=20, seed=0,
                          test_fraction=0.5), progress=False)
    ds = load_dataset(tmp_path / "d")
    torch.manual_seed(0)
    r2 = shape_probe(WorldModel(MODEL_PRESETS["tiny"]), ds["train"], ds["test"], n_train=200, n_test=100)
    assert {k: v["symmetry"] for k, v in r2.items()} == {"T": 1, "Z": 2}
    assert all(math.isfinite(v[t]) and v[t] <= 1 for v in r2.values() for t in SHAPE_PROBE_TARGETS)


def test_bad_learning_rate_is_refused(run):
    _, cfg, _ = run
    for bad in (0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match=r"lr_encoder must be a finite number in \(0, 1\]"):
            train(replace(cfg, lr_encoder=bad), progress=False)
    with pytest.raises(ValueError, match="valid presets: default, tiny"):
        train(replace(cfg, preset="huge"), progress=False)


def test_decoder_beats_the_mean_image(run):
    root, cfg, _ = run
    out = train_decoder(str(root / "run" / "model.pt"), epochs=6, progress=False)
    assert out["decoder_mse"] < 0.9 * out["mean_image_mse"]
    model, _ = load_checkpoint(root / "run" / "model.pt")
    dec = load_decoder(out["decoder"], model)
    img = dec(torch.zeros(2, model.visual_dim))
    assert img.shape == (2, 3, 64, 64)
    other = WorldModel(MODEL_PRESETS["tiny"])
    with pytest.raises(CheckpointError, match="different world model"):
        load_decoder(out["decoder"], other)


def test_cli_train_help_and_errors(tmp_path, capsys):
    assert cli_main(["train", "--help"]) == 0 and "--minutes" in capsys.readouterr().out
    assert cli_main(["train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "r")]) == 2
    assert "not a directory" in capsys.readouterr().err
