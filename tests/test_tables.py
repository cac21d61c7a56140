"""Result files (summary + episode sidecar) and the markdown tables made from them.

The committed tables under results/ are regenerated from the committed summaries and must come back
byte for byte: the proof that the summaries hold everything the tables show.
"""
from __future__ import annotations

import gzip
import json
import shlex
from pathlib import Path

import numpy as np
import pytest

from adajepa_mini import tables
from adajepa_mini.compare import compare
from adajepa_mini.evaluation import EvalConfig
from adajepa_mini.mpc import MPCConfig
from adajepa_mini.packs import EPISODES_PACK, pack_episodes, read_pack
from adajepa_mini.reports import comparison_table
from adajepa_mini.result_files import (EPISODES_SUFFIX, episodes_path, is_result_file, read_episodes, read_result,
                                       rerun_command, slim, write_result)
from adajepa_mini.storage import atomic_write_json, round_floats

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results"
SHIPPED_PUSHT = REPO / "adajepa_mini" / "checkpoints" / "pusht.pt"
TABLE_DIRS = (RESULTS, RESULTS / "pusht", RESULTS / "pushobj", RESULTS / "pushobj_small")
"""folders of compare summaries and the tables made from them"""
EPISODE_DIRS = sorted(p.parent for p in RESULTS.glob("*/" + EPISODES_PACK))
"""folders whose summaries' episode records are packed (``episodes.json.xz``: the tables and figures read them)"""
MADE_TABLES = sorted(p for d in TABLE_DIRS for p in d.glob("*.md") if tables.MADE_BY in p.read_text())
SUMMARIES = sorted(p for d in TABLE_DIRS for p in d.glob("*.json"))


@pytest.fixture(scope="module")
def small_compare(tmp_path_factory) -> dict:
    """A real compare result (frozen + one preset, 2 episodes of 2 MPC steps, shipped PushT model)."""
    cfg = EvalConfig(checkpoint=str(SHIPPED_PUSHT), episodes=2, seeds=(0,), mpc=MPCConfig(planner="gd", max_steps=2))
    return compare(cfg, ["predlast+enclast"], progress=False, command="python -m adajepa_mini compare (test)")


def test_committed_results_are_summaries_with_their_episode_records():
    """Summaries name their sidecar; a sidecar lies beside its summary, in its folder's episodes pack, or
    nowhere (then :func:`read_episodes` names the command that regenerates it); none without its summary."""
    summaries = SUMMARIES + [p for d in EPISODE_DIRS for p in sorted(d.glob("*.json")) if is_result_file(p)]
    assert SUMMARIES and EPISODE_DIRS, "no result summaries or episode packs under results/"
    for path in summaries:
        s = json.loads(path.read_text())
        assert "results" not in s and not isinstance(s.get("episodes"), list), f"{path.name} holds episode traces"
        assert path.stat().st_size < 100_000, f"{path.name} is {path.stat().st_size} bytes: not a summary"
        assert s["episodes_file"] == path.stem + EPISODES_SUFFIX
    sidecars = {p for d in {*TABLE_DIRS, *EPISODE_DIRS} for p in d.glob("*" + EPISODES_SUFFIX)}
    sidecars |= {d / name for d in EPISODE_DIRS for name in read_pack(d / EPISODES_PACK)}
    assert sidecars <= {episodes_path(p) for p in summaries}, "a sidecar without its summary"
    for d in EPISODE_DIRS:  # a packed folder holds every summary's records
        assert all(read_episodes(p) for p in sorted(d.glob("*.json")) if is_result_file(p)), d


def test_tables_and_figures_that_read_episode_records_regenerate_from_the_packs(tmp_path, monkeypatch):
    """The model-pair table (per-episode pairs) and the README's maze-paths figure read packed records."""
    monkeypatch.chdir(REPO)
    committed = RESULTS / "pointmaze_rope" / "models.md"
    text = committed.read_text()
    argv = shlex.split(text.rsplit(tables.MADE_BY, 1)[1].strip().strip("`"))[3:]
    argv[1] = str(tmp_path / "models.md")
    assert tables.main(argv) == 0
    assert (tmp_path / "models.md").read_text().replace(argv[1], str(committed.relative_to(REPO))) == text
    png = tmp_path / "paths.png"
    assert tables.main(["maze-paths", str(png), "results/pointmaze/medium_damping50_gd.json",
                        "--method", "predlast+enclast"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_sidecar_beside_its_summary_wins_over_the_pack(small_compare, tmp_path):
    path = tmp_path / "cmp.json"
    write_result(path, small_compare)
    records = read_episodes(path)
    pack_episodes(tmp_path)
    assert not episodes_path(path).exists() and read_episodes(path) == records  # read from the pack
    write_result(path, {**small_compare, "results": {"frozen": small_compare["results"]["frozen"]}})
    assert set(read_episodes(path)) == {"frozen"}  # the loose sidecar, newer than the pack


@pytest.mark.parametrize("path", MADE_TABLES, ids=lambda p: str(p.relative_to(RESULTS)))
def test_committed_tables_regenerate_byte_for_byte(path, tmp_path, monkeypatch):
    text = path.read_text()
    argv = shlex.split(text.rsplit(tables.MADE_BY, 1)[1].strip().strip("`"))[3:]  # after python -m adajepa_mini.tables
    out, name = tmp_path / path.name, str(path.relative_to(REPO))
    assert argv[1] == name
    argv[1] = str(out)
    monkeypatch.chdir(REPO)  # the tables name their inputs relative to the repository
    assert tables.main(argv) == 0
    assert out.read_text().replace(str(out), name) == text
    if argv[0] == "adaptation":  # the bar chart beside it: a PNG of the committed chart's size
        png, committed = out.with_suffix(".png").read_bytes(), path.with_suffix(".png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and png[16:24] == committed[16:24]


@pytest.mark.parametrize("path", [p for p in SUMMARIES if p.with_suffix(".md").exists()], ids=lambda p: str(p.relative_to(RESULTS)))
def test_compare_tables_regenerate_from_summaries(path):
    """Every compare's own table (rows above its command line) comes back from the summary alone."""
    s = read_result(path)
    table = comparison_table(s["methods"], s["paired"], s["command"])
    committed = path.with_suffix(".md").read_text()
    assert table.split("\n\nCommand:")[0] == committed.split("\n\nCommand:")[0]


def test_episode_records_restore_the_run_layout(small_compare, tmp_path):
    path = tmp_path / "cmp.json"
    write_result(path, small_compare)
    summary = json.loads(path.read_text())
    assert "results" not in summary and summary["episodes_file"] == "cmp.episodes.json.gz"
    assert summary["methods"] == json.loads(json.dumps(round_floats(small_compare["methods"], 6)))
    full = read_result(path, episodes=True)
    for name, run in small_compare["results"].items():
        got = full["results"][name]["episodes"]
        assert [(e["seed"], e["index"], e["success"], e["mpc_steps"]) for e in got] == \
               [(e["seed"], e["index"], e["success"], e["mpc_steps"]) for e in run["episodes"]]
        assert all("steps" not in e for e in got) and all(len(e["steps"]) >= 1 for e in run["episodes"])
        assert got[0]["start_state"] == pytest.approx(run["episodes"][0]["start_state"], rel=1e-5)
        for e, full_e in zip(got, run["episodes"]):  # the path of true states after each MPC step is kept
            assert len(e["path"]) == len(full_e["steps"])
            assert np.ravel(e["path"]) == pytest.approx(np.ravel([st["state"] for st in full_e["steps"]]), rel=1e-5)
    first = episodes_path(path).read_bytes()
    write_result(path, small_compare)
    assert episodes_path(path).read_bytes() == first, "same records, different sidecar bytes"
    assert set(json.loads(gzip.decompress(first))) == {"frozen", "predlast+enclast"}


def test_slim_turns_a_single_file_result_into_summary_and_sidecar(small_compare, tmp_path):
    fat = tmp_path / "fat.json"
    atomic_write_json(fat, small_compare, digits=6, indent=1)  # the layout compare --out writes
    as_written = read_result(fat, episodes=True)
    before, after = slim(fat)
    assert after < before and episodes_path(fat).is_file()
    restored = read_result(fat, episodes=True)
    assert restored.pop("episodes_file") == "fat.episodes.json.gz"
    assert restored.pop("format") == "adajepa_mini.result" and "format" not in as_written  # the rewrite marks it ours
    assert restored == as_written
    assert slim(fat)[0] == fat.stat().st_size  # a summary stays as it is
    episodes_path(fat).unlink()
    with pytest.raises(FileNotFoundError, match=r"regenerate them with `python -m adajepa_mini compare \(test\)`"):
        read_episodes(fat)


def test_evaluation_rows_and_commands(small_compare, tmp_path, capsys):
    path = tmp_path / "cmp.json"
    write_result(path, small_compare)
    one = tmp_path / "frozen.json"
    write_result(one, small_compare["results"]["frozen"])
    assert read_result(one, episodes=True)["episodes"][0]["index"] == 0
    command = rerun_command(read_result(one), one)
    assert command.startswith(f"python -m adajepa_mini evaluate --checkpoint {SHIPPED_PUSHT} --data ")
    assert command.endswith(f"--planner gd --episodes 2 --max-steps 2 --seeds 0 --out {one}")
    out = tmp_path / "t.md"
    assert tables.main(["evaluations", str(out), str(one), f"{path}:predlast+enclast"]) == 0
    text = out.read_text()
    assert "| frozen (frozen) | gd |" in text and "| predlast+enclast (cmp) | gd |" in text
    assert "Start-to-goal distribution" in text and "- `python -m adajepa_mini compare (test)`" in text
    assert text.rstrip().endswith(f"`python -m adajepa_mini.tables evaluations {out} {one} {path}:predlast+enclast`")
    with pytest.raises(ValueError, match="no method 'lora'; methods there: frozen, predlast\\+enclast"):
        tables.main(["evaluations", str(out), f"{path}:lora"])
    assert tables.main(["command", str(path)]) == 0
    assert capsys.readouterr().out.strip().endswith("python -m adajepa_mini compare (test)")


def test_pointmaze_rows_carry_the_pointmaze_issues_targets():
    maze = {"env": "pointmaze", "shape": "T", "shift": None, "maze": "medium", "mass_scale": 1.0, "damping_scale": 1.0}
    assert tables.target(maze, 0.76, 0.70) == "frozen >= 70%: met"
    assert tables.target(maze, 0.65, 0.90) == "frozen >= 70%: **MISSED**"
    assert tables.target({**maze, "damping_scale": 20.0}, 0.70, 0.69) == ">= frozen: **MISSED**"
    assert tables.target({**maze, "mass_scale": 0.2}, 0.70, 0.70) == ">= frozen: met"
    assert tables.target({**maze, "maze": "heldout"}, 0.40, 0.50) == ">= +10: met"
    assert tables.target({**maze, "maze": "heldout"}, 0.40, 0.49) == ">= +10: **MISSED**"


def test_models_table_pairs_two_checkpoints_on_the_same_episodes(tmp_path):
    from adajepa_mini.tables import models_table
    base = "results/pointmaze/medium_clean_gd.json"
    lines = models_table([base, base])
    rows = [line for line in lines if line.startswith("| PointMaze")]
    assert len(rows) == 3 and all("| +0.0 | 0 / 0 (p=1.00) |" in r for r in rows)
    with pytest.raises(ValueError, match="differ in damping_scale"):
        models_table([base, "results/pointmaze/medium_damping20_gd.json"])
    with pytest.raises(ValueError, match="pairs"):
        models_table([base])
