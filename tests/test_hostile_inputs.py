"""Regression tests of issue 40's hostile inputs, each with the exact input the issue reports: image sizes end to
end, every output path protected, metrics that never report a missing value as 0, memory estimated before work,
and clear errors for empty splits, short trajectories, directories and bad image sizes."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from adajepa_mini import cli
from adajepa_mini import data as D
from adajepa_mini.checkpoint import save_checkpoint
from adajepa_mini.memory import MEMORY_ENV
from adajepa_mini.model import MODEL_PRESETS, WorldModel
from adajepa_mini.result_files import RESULT_FORMAT, read_result
from adajepa_mini.train import TrainConfig, train

TINY_CEM = ["--planner", "cem", "--cem-samples", "8", "--cem-topk", "2", "--cem-iterations", "1", "--cem-horizon", "2"]
ORACLE = ["evaluate", "--planner", "oracle", "--episodes", "1", "--seeds", "0", "--max-steps", "1", "--quiet"]


def tree(root: Path) -> list[tuple[str, bytes]]:
    """Every path under ``root`` with its bytes (b"" for folders): to show that nothing changed."""
    return sorted((str(p), p.read_bytes() if p.is_file() else b"") for p in root.rglob("*"))


def refused(argv: list[str], capsys: pytest.CaptureFixture, *needles: str) -> str:
    """Run the CLI, expect exit 2 with one ``error:`` line and no traceback holding every needle."""
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err and err.count("\n") == 1, err
    for needle in needles:
        assert needle in err, err
    return err


def tiny_checkpoint(root: Path, image_size: int) -> Path:
    """A dataset of ``image_size`` px frames under ``root/data`` and an untrained tiny model of that size on it."""
    D.collect(D.CollectConfig(out=str(root / "data"), trajectories=8, steps=30, seed=1, test_fraction=0.25,
                              image_size=image_size), progress=False)
    ds = D.load_dataset(root / "data")
    torch.manual_seed(0)
    model = WorldModel(replace(MODEL_PRESETS["tiny"], image_size=image_size)).eval()
    s = ds.stats
    model.set_normalization(s["proprio_mean"], s["proprio_std"], s["action_mean"], s["action_std"])
    save_checkpoint(root / "m.pt", model, dataset={"path": str(root / "data"), **ds.meta["env_config"]})
    return root / "m.pt"


@pytest.fixture(scope="module")
def worlds(tmp_path_factory) -> dict[int, Path]:
    """Checkpoints (with their datasets beside them) of a 32 px and a 64 px tiny model."""
    root = tmp_path_factory.mktemp("worlds")
    return {size: tiny_checkpoint(root / str(size), size) for size in (32, 64)}


# ------------------------------------------------------------------------------------------- tracebacks
def test_evaluate_plays_a_model_trained_at_any_image_size(worlds, tmp_path, capsys):
    out = tmp_path / "ev.json"
    argv = ["evaluate", "--checkpoint", str(worlds[32]), "--episodes", "1", "--seeds", "0", "--max-steps", "1",
            *TINY_CEM, "--out", str(out), "--quiet"]
    assert cli.main(argv) == 0, capsys.readouterr().err
    assert read_result(out)["n_episodes"] == 1


def test_the_viewer_plays_a_model_trained_at_any_image_size(worlds):
    from viewer.bundle import load_bundle
    from viewer.episode import EpisodeRunner
    from viewer.spec import RunSpec

    runner = EpisodeRunner({"pushobj": load_bundle(worlds[32])})
    problem = runner.problem(RunSpec())
    assert problem.env.image_size == 32
    assert problem.env.render_state(problem.goal.goal_state).shape == (32, 32, 3)


@pytest.mark.parametrize("model,data", [(32, 64), (64, 32)])
def test_train_decoder_refuses_a_dataset_of_another_image_size(worlds, tmp_path, capsys, model, data):
    refused(["train-decoder", "--checkpoint", str(worlds[model]), "--data", str(worlds[data].parent / "data"),
             "--out", str(tmp_path / "dec.pt"), "--quiet"], capsys,
            "argument --data:", f"holds {data} px frames", f"encodes {model} px frames")
    assert not (tmp_path / "dec.pt").exists()


@pytest.mark.parametrize("content", [b'{"label": "x"}', b"\x89\x00\xff\xfe binary"], ids=["no config", "binary"])
@pytest.mark.parametrize("command", ["command", "evaluations"])
def test_tables_name_a_file_that_is_not_a_result(tmp_path, capsys, content, command):
    bad = tmp_path / "bad.json"
    bad.write_bytes(content)
    argv = ["tables", "command", str(bad)] if command == "command" else \
        ["tables", "evaluations", str(tmp_path / "t.md"), str(bad)]
    refused(argv, capsys, f"result {bad} is not")
    assert not (tmp_path / "t.md").exists()


# ------------------------------------------------------------------------------------------- data loss
@pytest.fixture(scope="module")
def goal_data(tmp_path_factory) -> Path:
    """A small 64 px dataset for oracle evaluations (its test split gives the goals)."""
    out = tmp_path_factory.mktemp("goals") / "data"
    D.collect(D.CollectConfig(out=str(out), trajectories=8, steps=30, seed=1, test_fraction=0.25), progress=False)
    return out


@pytest.mark.parametrize("maker", ["photo", "matplotlib figure"])
def test_evaluate_never_replaces_a_png_it_did_not_write(goal_data, tmp_path, capsys, maker):
    png = tmp_path / "X.png"
    if maker == "photo":
        Image.fromarray(np.full((4, 4, 3), 200, np.uint8)).save(png)
    else:  # e.g. the README's figure: matplotlib-made, but no result of ours beside it
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        plt.figure().savefig(png)
        plt.close("all")
    before = tree(tmp_path)
    refused(ORACLE + ["--data", str(goal_data), "--out", str(tmp_path / "X.json")], capsys,
            "argument --out:", "X.png", "not written by adajepa-mini")
    assert tree(tmp_path) == before


def test_evaluate_replaces_its_own_png_and_result(goal_data, tmp_path, capsys):
    argv = ORACLE + ["--data", str(goal_data), "--out", str(tmp_path / "X.json")]
    assert cli.main(argv) == 0 and cli.main(argv) == 0
    assert json.loads((tmp_path / "X.json").read_text())["format"] == RESULT_FORMAT


@pytest.mark.parametrize("name", ["OUT.png", "OUT.txt", "OUT.md"])
def test_tables_evaluations_never_replaces_a_file_it_did_not_write(goal_data, tmp_path, capsys, name):
    result = tmp_path / "r.json"
    assert cli.main(ORACLE + ["--data", str(goal_data), "--out", str(result)]) == 0
    capsys.readouterr()
    out = tmp_path / name
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(out, format="PNG") if name.endswith(".png") \
        else out.write_text("my notes\n")
    before = out.read_bytes()
    refused(["tables", "evaluations", str(out), str(result)], capsys, "not written by adajepa-mini")
    assert out.read_bytes() == before
    table = tmp_path / "table.md"   # its own table is regenerated in place
    assert cli.main(["tables", "evaluations", str(table), str(result)]) == 0
    assert cli.main(["tables", "evaluations", str(table), str(result)]) == 0


def test_evaluate_replaces_a_result_of_another_command_only_with_overwrite(goal_data, tmp_path, capsys):
    out = tmp_path / "X.json"
    compare_result = {"format": RESULT_FORMAT, "config": {"planner": "cem", "seeds": [0]}, "command": "compare",
                      "methods": {"frozen": {}}, "paired": {}}
    out.write_text(json.dumps(compare_result))
    argv = ORACLE + ["--data", str(goal_data), "--out", str(out)]
    refused(argv, capsys, "argument --out:", "is a result of compare, not evaluate", "--overwrite")
    assert json.loads(out.read_text()) == compare_result
    assert cli.main(argv + ["--overwrite"]) == 0
    assert read_result(out)["label"] == "oracle"


def test_a_json_with_a_config_and_a_label_is_not_taken_for_a_result(goal_data, tmp_path, capsys):
    out = tmp_path / "X.json"
    out.write_text(json.dumps({"config": {"mine": 1}, "label": "my notes"}))
    before = tree(tmp_path)
    refused(ORACLE + ["--data", str(goal_data), "--out", str(out), "--overwrite"], capsys, "not written by adajepa-mini")
    assert tree(tmp_path) == before


# ----------------------------------------------------------------------------------- a metric that lies
def test_training_on_trajectories_shorter_than_the_rollout_reports_none_and_selects_on_val_pred(tmp_path):
    D.collect(D.CollectConfig(out=str(tmp_path / "data"), trajectories=8, steps=20, seed=1, test_fraction=0.25),
              progress=False)
    metrics = train(TrainConfig(data=str(tmp_path / "data"), out=str(tmp_path / "run"), steps=4, preset="tiny",
                                batch_size=4, val_windows=16, probe=False, log_every=1), progress=False)
    record = metrics["epochs"][0]
    assert record["val_rollout5"] is None and record["val_rollout5_copy"] is None
    assert record["score"] > 0 and record["score"] == pytest.approx(record["val_pred"] / record["val_copy_last"],
                                                                     rel=1e-3)
    assert metrics["selection_metric"].startswith("val_pred (the test trajectories' 20 steps are shorter")
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["epochs"][0]["val_rollout5"] is None


# ------------------------------------------------------------------------------------ memory before work
def test_collect_refuses_frames_that_do_not_fit_in_memory(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv(MEMORY_ENV, str(12 * 2**30))
    monkeypatch.setattr(D, "rollout", lambda *a, **k: pytest.fail("collected before refusing"))
    refused(["collect", "--out", str(tmp_path / "big"), "--image-size", "1024", "--trajectories", "160",
             "--steps", "15", "--quiet"], capsys,
            "argument --trajectories: trajectories 160 needs about 15.0 GiB", "the largest trajectories that fits is")
    assert list(tmp_path.iterdir()) == []


def test_train_refuses_a_batch_whose_activations_do_not_fit_in_memory(tmp_path, capsys, monkeypatch):
    D.collect(D.CollectConfig(out=str(tmp_path / "data"), trajectories=4, steps=330, seed=1, test_fraction=0.25),
              progress=False)
    monkeypatch.setenv(MEMORY_ENV, str(16 * 2**30))
    refused(["train", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "run"), "--batch-size", "2048",
             "--window", "64", "--steps", "1", "--quiet"], capsys,
            "argument --batch-size: batch_size 2048 needs about", "the largest batch_size that fits is")
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())


# -------------------------------------------------------------------------------------------- clear errors
def test_collect_refuses_a_test_fraction_that_holds_out_nothing(tmp_path, capsys):
    refused(["collect", "--out", str(tmp_path / "d"), "--trajectories", "5", "--test-fraction", "0.1", "--quiet"],
            capsys, "argument --test-fraction:", "holds out none", "test split")
    assert list(tmp_path.iterdir()) == []


def test_train_refuses_an_empty_test_split_naming_it(tmp_path, capsys):
    D.collect(D.CollectConfig(out=str(tmp_path / "d"), trajectories=5, steps=20, test_fraction=0.0), progress=False)
    refused(["train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "run"), "--preset", "tiny",
             "--steps", "1", "--quiet"], capsys, "argument --data:", "the test split of", "is empty (0 trajectories)")


def test_a_goal_offset_longer_than_the_trajectories_names_it(tmp_path, capsys):
    D.collect(D.CollectConfig(out=str(tmp_path / "d"), trajectories=8, steps=20, test_fraction=0.25), progress=False)
    err = refused(ORACLE + ["--data", str(tmp_path / "d")], capsys,
                  "argument --goal-offset: goal_offset 25 is longer than the held-out trajectories' 20 steps")
    assert "--env" not in err and "threshold" not in err


def test_a_checkpoint_directory_is_called_a_directory(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    refused(["evaluate", "--checkpoint", str(tmp_path / "run"), "--quiet"], capsys,
            "is a directory, not a checkpoint file", "RUN/model.pt")


def test_collect_refuses_an_image_size_the_model_cannot_train_on(tmp_path, capsys):
    refused(["collect", "--out", str(tmp_path / "d"), "--image-size", "17", "--quiet"], capsys,
            "argument --image-size: image_size 17", "multiple of its total stride 8", "e.g. 16 or 24")
    assert list(tmp_path.iterdir()) == []


def test_a_refused_experiment_writes_nothing(tmp_path, capsys):
    out = tmp_path / "exp"
    refused(["experiment", "ablation-layers", "--quick", "--out", str(out), "--reuse", str(tmp_path / "MISSING"),
             "--quiet"], capsys, "MISSING", "is not a directory")
    assert not out.exists()
