"""compare: frozen vs presets on identical problems, paired statistics, outputs."""
import json

import pytest

from adajepa_mini.checkpoint import save_checkpoint
from adajepa_mini.compare import compare, mcnemar_p, paired
from adajepa_mini.evaluation import EvalConfig
from adajepa_mini.mpc import MPCConfig


def test_mcnemar_and_paired_counts():
    assert mcnemar_p(0, 0) == 1.0
    assert mcnemar_p(0, 10) == pytest.approx(2 / 1024)
    f = {"episodes": [{"seed": 0, "index": i, "success": s} for i, s in enumerate([1, 1, 0, 0])]}
    a = {"episodes": [{"seed": 0, "index": i, "success": s} for i, s in enumerate([1, 0, 1, 1])]}
    p = paired(f, a)
    assert (p["both"], p["only_frozen"], p["only_adapted"], p["neither"]) == (1, 1, 2, 0)


def test_compare_runs_frozen_and_presets_on_the_same_episodes(tmp_path, tiny_world):
    _, model = tiny_world(tmp_path, seed=3)
    save_checkpoint(tmp_path / "m.pt", model, dataset={"path": str(tmp_path / "data")})
    cfg = EvalConfig(checkpoint=str(tmp_path / "m.pt"), episodes=2, seeds=(0,), mpc=MPCConfig(max_steps=2))
    out = compare(cfg, ["predlast+enclast"], out=str(tmp_path / "cmp.json"), progress=False, command="test")
    res = out["results"]
    starts = lambda r: [(e["seed"], e["index"], tuple(e["start_state"])) for e in r["episodes"]]  # noqa: E731
    assert starts(res["frozen"]) == starts(res["predlast+enclast"])
    adapted_steps = [st for e in res["predlast+enclast"]["episodes"] for st in e["steps"]]
    assert all(st["adapt"] is not None and "loss_before" in st["adapt"] for st in adapted_steps)
    assert all(st["adapt"] is None for e in res["frozen"]["episodes"] for st in e["steps"])
    assert out["paired"]["predlast+enclast"]["pairs"] == 2
    saved = json.loads((tmp_path / "cmp.json").read_text())
    assert set(saved["methods"]) == {"frozen", "predlast+enclast"}
    md = (tmp_path / "cmp.md").read_text()
    assert "| frozen |" in md and "Command: `test`" in md
    assert (tmp_path / "cmp.png").stat().st_size > 5000
    with pytest.raises(ValueError, match="valid"):
        compare(cfg, ["predeverything"], progress=False)


def test_grid_expands_every_preset_and_types_the_values():
    from adajepa_mini.compare import parse_grid, variants

    grid = parse_grid(["lr_scale=0.3,3", "optimizer=adam,sgd", "stop_grad=false"])
    assert grid == {"lr_scale": [0.3, 3.0], "optimizer": ["adam", "sgd"], "stop_grad": [False]}
    v = variants(["predlast+enclast", "lora"], {"steps": 2}, grid)
    assert len(v) == 8
    c = v["lora lr_scale=3.0 optimizer=sgd stop_grad=False"]
    assert (c.preset, c.lr_scale, c.optimizer, c.stop_grad, c.steps) == ("lora", 3.0, "sgd", False, 2)
    with pytest.raises(ValueError, match="KEY one of lr_scale"):
        parse_grid(["lora_rank=4"])
    with pytest.raises(ValueError, match="bad grid values"):
        parse_grid(["steps=one"])
    with pytest.raises(ValueError, match=r"bad grid values in 'lr_scale=1,-1': lr_scale must be a finite number in \(0"):
        parse_grid(["lr_scale=1,-1"])
