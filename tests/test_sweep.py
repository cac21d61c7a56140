"""The sweep runner: the same results through 1 and 2 local workers and through Ray, resuming an interrupted
sweep without recomputing finished cells, failing cells recorded without stopping the others, bad input."""
from __future__ import annotations

import gzip
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from adajepa_mini.cells import config_from_dict
from adajepa_mini.checkpoint import save_checkpoint
from adajepa_mini.evaluation import EvalConfig
from adajepa_mini.mpc import MPCConfig
from adajepa_mini.planning import CEMConfig
from adajepa_mini.config_cli import OneLineErrorParser
from adajepa_mini.sweep import Cell, add_sweep_arguments, run_sweep, sweep_options

TIMING_KEYS = ("wall_s", "plan_ms", "adapt_ms", "plan_ms_median", "adapt_ms_median")
"""wall-clock fields of an evaluation result: everything else is deterministic by seed"""


def without_timings(obj):
    if isinstance(obj, dict):
        return {k: without_timings(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [without_timings(v) for v in obj]
    return obj


def counted_cell(spec: dict) -> dict:
    """A test cell: appends a line to ``spec["log"]`` (so a test counts its runs), raises KeyboardInterrupt
    while the file ``spec["interrupt_if"]`` exists, ValueError if ``spec["fail"]``; returns 2 * x."""
    with open(spec["log"], "a") as f:
        f.write(spec["name"] + "\n")
    if spec.get("interrupt_if") and Path(spec["interrupt_if"]).exists():
        raise KeyboardInterrupt
    if spec.get("fail"):
        raise ValueError(f"cell {spec['name']} was told to fail")
    return {"x2": 2 * spec["x"]}


COUNTED = f"{__name__}:counted_cell"


def traced_cell(spec: dict) -> dict:
    """A test cell with an evaluation's shape: a float, and per-step records with a bulky ``state``."""
    with open(spec["log"], "a") as f:
        f.write(spec["name"] + "\n")
    return {"value": spec["x"] / 3, "episodes": [{"success": True, "mpc_steps": 7,
                                                  "steps": [{"state": [spec["x"] / 7] * 5, "plan_ms": 12.345678}]}]}


TRACED = f"{__name__}:traced_cell"


def runs(log: Path) -> dict[str, int]:
    names = log.read_text().split() if log.exists() else []
    return {n: names.count(n) for n in set(names)}


@pytest.fixture(scope="module")
def eval_grid(tmp_path_factory, tiny_world) -> list[Cell]:
    """Four tiny evaluate cells (no shift and blur x two seeds, 2 episodes of 2 MPC steps each, CEM and GD)."""
    root = tmp_path_factory.mktemp("sweep_world")
    _, model = tiny_world(root, trajectories=8, steps=30)
    save_checkpoint(root / "m.pt", model, dataset={"path": str(root / "data")})
    cells = []
    for shift in (None, "blur"):
        for seed in (0, 1):
            mpc = {"max_steps": 2, "planner": "cem" if seed == 0 else "gd"}
            mpc.update({"cem": {"samples": 32, "topk": 4, "iterations": 3}} if seed == 0 else {"gd": {"steps": 5}})
            cells.append(Cell(f"{shift or 'none'}-s{seed}", "adajepa_mini.cells:evaluate_cell",
                              {"eval": {"checkpoint": str(root / "m.pt"), "shift": shift, "seeds": [seed],
                                        "episodes": 2, "batch": 2, "mpc": mpc}}))
    return cells


@pytest.fixture(scope="module")
def one_worker(eval_grid, tmp_path_factory) -> dict:
    return run_sweep(eval_grid, tmp_path_factory.mktemp("one") / "sweep", workers=1, progress=False)


def test_one_and_two_local_workers_give_the_same_results(eval_grid, one_worker, tmp_path):
    two = run_sweep(eval_grid, tmp_path / "two", workers=2, progress=False)
    assert (one_worker["workers"], two["workers"]) == (1, 2)
    ids = [c.id for c in eval_grid]
    assert set(one_worker["done"]) == set(ids) and not one_worker["failed"]
    assert set(two["done"]) == set(ids) and not two["failed"] and list(two["results"]) == ids
    assert without_timings(one_worker["results"]) == without_timings(two["results"])
    r = two["results"]["blur-s1"]
    assert (r["config"]["shift"], r["config"]["planner"], r["config"]["seeds"], r["n_episodes"]) == ("blur", "gd", [1], 2)
    record = json.loads((tmp_path / "two" / "cells" / "blur-s1.json").read_text())
    assert record["spec"] == eval_grid[3].spec and record["result"] == r
    summary = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert summary["cells"] == 4 and set(summary["cell_wall_s"]) == set(ids) and summary["interrupted"] is False


def require_ray():
    """The ray module: skipped where it is not installed, but in CI (``$CI`` set, as ``.ci/run`` does, which installs
    environment-ray.txt) a missing ray fails, so the Ray path is never silently untested there."""
    if os.environ.get("CI"):
        import ray
        return ray
    return pytest.importorskip("ray", reason="ray is not installed (pip install -r environment-ray.txt)")


def test_the_same_grid_through_ray_gives_the_same_results(eval_grid, one_worker, tmp_path):
    ray = require_ray()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = run_sweep(eval_grid, tmp_path / "ray", executor="ray", progress=False)
    finally:
        ray.shutdown()
    assert set(out["done"]) == {c.id for c in eval_grid} and not out["failed"]
    assert without_timings(out["results"]) == without_timings(one_worker["results"])


def blocking_cell(spec: dict) -> dict:
    """A test cell that logs its start and, while the file ``spec["block_if"]`` exists, waits (at most a minute):
    the cell still running when its sweep is killed."""
    with open(spec["log"], "a") as f:
        f.write(spec["name"] + "\n")
    deadline = time.monotonic() + 60
    while spec.get("block_if") and Path(spec["block_if"]).exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    return {"x2": 2 * spec["x"]}


RAY_KILL_SCRIPT = """
import json, sys
import ray
from adajepa_mini.sweep import Cell, run_sweep
cells, out, env = json.loads(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": env})
run_sweep([Cell(**c) for c in cells], out, executor="ray", progress=False)
"""


def test_a_ray_sweep_killed_midway_resumes_without_recomputing_finished_cells(tmp_path):
    """A real local Ray: the driver is SIGKILLed while one cell runs; the resumed sweep (on Ray again) runs only
    that cell, and the finished ones are neither recomputed nor rewritten."""
    ray = require_ray()
    log, block, out = tmp_path / "runs.log", tmp_path / "block", tmp_path / "sweep"
    block.touch()
    fn = f"{__name__}:blocking_cell"
    cells = [Cell(n, fn, {"name": n, "x": i, "log": str(log), "block_if": str(block) if n == "c" else None})
             for i, n in enumerate("abcd")]
    here = str(Path(__file__).parent)
    env = {"PYTHONPATH": os.pathsep.join([here, str(Path(__file__).parents[1])])}  # the workers import this module
    child = subprocess.Popen([sys.executable, "-c", RAY_KILL_SCRIPT, json.dumps([vars(c) for c in cells]), str(out),
                              json.dumps(env)], env={**os.environ, **env}, start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not (all((out / "cells" / f"{n}.json").exists() for n in "abd") and "c" in runs(log)):
            assert child.poll() is None and time.monotonic() < deadline, "the Ray sweep ended or stalled"
            time.sleep(0.2)
    finally:
        os.killpg(child.pid, signal.SIGKILL)  # the driver and every process it started
        child.wait()
    assert not (out / "cells" / "c.json").exists()
    finished = {n: (out / "cells" / f"{n}.json").stat().st_mtime_ns for n in "abd"}
    block.unlink()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": env})
    try:
        resumed = run_sweep(cells, out, executor="ray", progress=False)
    finally:
        ray.shutdown()
    assert sorted(resumed["skipped"]) == ["a", "b", "d"] and resumed["done"] == ["c"] and not resumed["failed"]
    assert resumed["results"]["c"] == {"x2": 4}
    assert {n: (out / "cells" / f"{n}.json").stat().st_mtime_ns for n in "abd"} == finished
    assert runs(log) == {"a": 1, "b": 1, "c": 2, "d": 1}


def test_an_interrupted_sweep_resumes_without_recomputing_finished_cells(tmp_path, capsys):
    log, flag, out = tmp_path / "runs.log", tmp_path / "interrupt", tmp_path / "sweep"
    flag.touch()
    cells = [Cell(n, COUNTED, {"name": n, "x": i, "log": str(log), "interrupt_if": str(flag) if n == "c" else None})
             for i, n in enumerate("abcd")]
    with pytest.raises(KeyboardInterrupt):  # one worker: a and b finish, then c stops the sweep
        run_sweep(cells, out, workers=1, progress=False)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["done"] == ["a", "b"]
    finished = {n: (out / "cells" / f"{n}.json").stat().st_mtime_ns for n in "ab"}
    assert not (out / "cells" / "c.json").exists()
    flag.unlink()
    before = runs(log)
    resumed = run_sweep(cells, out, workers=2, progress=False)
    assert resumed["skipped"] == ["a", "b"] and sorted(resumed["done"]) == ["c", "d"]
    assert set(resumed["cell_wall_s"]) == set("abcd")  # the loaded cells keep their recorded times
    assert {n: (out / "cells" / f"{n}.json").stat().st_mtime_ns for n in "ab"} == finished
    after = runs(log)
    assert (after["a"], after["b"], after["c"]) == (1, 1, before["c"] + 1)
    assert resumed["results"] == {n: {"x2": 2 * i} for i, n in enumerate("abcd")}

    cells[1] = Cell("b", COUNTED, {**cells[1].spec, "x": 10})  # a changed spec is recomputed, and said so
    again = run_sweep(cells, out, progress=False)
    assert again["changed"] == again["done"] == ["b"] and again["results"]["b"] == {"x2": 20}
    assert "cell b: its spec or fn changed" in capsys.readouterr().err
    assert runs(log)["b"] == 2 and runs(log)["a"] == 1


def test_only_runs_the_matching_cells_and_a_later_run_adds_the_rest(tmp_path):
    log, out = tmp_path / "runs.log", tmp_path / "sweep"
    cells = [Cell(f"{n}-{p}", COUNTED, {"name": f"{n}-{p}", "x": i, "log": str(log)})
             for i, (n, p) in enumerate((n, p) for n in "ab" for p in ("cem", "gd"))]
    part = run_sweep(cells, out, workers=1, progress=False, only="*-gd")
    assert sorted(part["done"]) == ["a-gd", "b-gd"] and part["not_run"] == ["a-cem", "b-cem"]
    assert list(part["results"]) == ["a-gd", "b-gd"] and set(runs(log)) == {"a-gd", "b-gd"}
    other = run_sweep(cells, out, workers=1, progress=False, only="a-*")  # finished cells are loaded, not rerun
    assert other["done"] == ["a-cem"] and other["skipped"] == ["a-gd", "b-gd"] and other["not_run"] == ["b-cem"]
    assert list(other["results"]) == ["a-cem", "a-gd", "b-gd"]
    rest = run_sweep(cells, out, workers=1, progress=False)
    assert rest["done"] == ["b-cem"] and not rest["not_run"] and runs(log) == {c.id: 1 for c in cells}
    with pytest.raises(ValueError, match=r"only='\*-mppi' matches none of the 4 cell ids \(e\.g\. a-cem"):
        run_sweep(cells, out, progress=False, only="*-mppi")


def test_a_failing_cell_is_recorded_and_does_not_stop_the_others(tmp_path, capsys):
    log, out = tmp_path / "runs.log", tmp_path / "sweep"
    cells = [Cell(n, COUNTED, {"name": n, "x": i, "log": str(log), "fail": n == "b"}) for i, n in enumerate("abc")]
    first = run_sweep(cells, out, workers=2, progress=False)
    assert sorted(first["done"]) == ["a", "c"] and first["failed"] == ["b"]
    assert first["errors"]["b"] == "ValueError: cell b was told to fail" and "b" not in first["results"]
    err = json.loads((out / "cells" / "b.error.json").read_text())
    assert err["spec"] == cells[1].spec and "raise ValueError" in err["traceback"]
    assert "cell b failed: ValueError: cell b was told to fail" in capsys.readouterr().err
    cells[1] = Cell("b", COUNTED, {**cells[1].spec, "fail": False})  # a rerun retries it; it succeeds now
    second = run_sweep(cells, out, progress=False)
    assert second["done"] == ["b"] and sorted(second["skipped"]) == ["a", "c"] and not second["failed"]
    assert not (out / "cells" / "b.error.json").exists() and runs(log) == {"a": 1, "b": 2, "c": 1}
    third = run_sweep(cells, out, progress=False)  # nothing left to run: no pool, every result read back
    assert third["skipped"] == ["a", "b", "c"] and not third["done"] and runs(log) == {"a": 1, "b": 2, "c": 1}
    assert third["results"] == {n: {"x2": 2 * i} for i, n in enumerate("abc")}


@pytest.mark.parametrize("cells, kw, match", [
    ([Cell("a", COUNTED, {}), Cell("a", COUNTED, {})], {}, "cell id 'a' appears more than once"),
    ([Cell("a", COUNTED, {})], {"executor": "slurm"}, "unknown executor 'slurm'; valid executors: local, ray"),
    ([Cell("a", COUNTED, {"f": open})], {}, "cell 'a': its spec is not JSON-serialisable"),
    ([Cell("a", COUNTED, {"x": float("nan")})], {}, "not JSON-serialisable"),
    ([Cell("a/b", COUNTED, {})], {}, "cell id 'a/b'"),
    ([Cell("a.error", COUNTED, {})], {}, "not ending in '.error'"),
    ([Cell("a", "adajepa_mini.cells:no_such", {})], {}, "has no function 'no_such'"),
    ([Cell("a", "adajepa_mini.cells.evaluate_cell", {})], {}, "'package.module:function'"),
    ([Cell("a", COUNTED, {})], {"workers": 0}, r"workers must be an integer in >= 1"),
    ([Cell("a", COUNTED, {})], {"executor": "ray", "workers": 2}, "workers: applies to executor 'local'"),
    ([Cell("a", COUNTED, {})], {"ray_address": "auto"}, "needs executor 'ray'"),
])
def test_bad_input_is_refused_before_any_work(tmp_path, cells, kw, match):
    with pytest.raises(ValueError, match=match):
        run_sweep(cells, tmp_path / "sweep", progress=False, **kw)
    assert not (tmp_path / "sweep").exists()


def test_a_foreign_directory_is_not_used(tmp_path):
    (tmp_path / "mine.txt").write_text("keep")
    with pytest.raises(ValueError, match="not written by adajepa-mini"):
        run_sweep([Cell("a", COUNTED, {})], tmp_path, progress=False)
    assert [p.name for p in tmp_path.iterdir()] == ["mine.txt"]


def test_config_from_dict_builds_nested_configs_and_names_unknown_fields():
    cfg = config_from_dict(EvalConfig, {"shape": "L", "seeds": [3, 4], "mpc": {"max_steps": 4, "cem": {"samples": 8}}})
    assert cfg == EvalConfig(shape="L", seeds=(3, 4), mpc=MPCConfig(max_steps=4, cem=CEMConfig(samples=8)))
    with pytest.raises(ValueError, match=r"eval\.mpc\.cem\.sample: unknown CEMConfig field; valid fields: horizon"):
        config_from_dict(EvalConfig, {"mpc": {"cem": {"sample": 8}}}, "eval.")
    with pytest.raises(ValueError, match="eval.mpc must be a dict of MPCConfig fields"):
        config_from_dict(EvalConfig, {"mpc": 3}, "eval.")


def test_the_executor_flags_choose_the_executor():
    p = OneLineErrorParser()
    add_sweep_arguments(p)
    assert sweep_options(p.parse_args([])) == {"executor": "local", "workers": None, "ray_address": None,
                                               "reuse": None}
    assert sweep_options(p.parse_args(["--workers", "3"]))["workers"] == 3
    assert sweep_options(p.parse_args(["--ray-address", "auto"])) == {"executor": "ray", "workers": None,
                                                                       "ray_address": "auto", "reuse": None}
    assert sweep_options(p.parse_args(["--reuse", "results/a", "results/b"]))["reuse"] == ["results/a", "results/b"]


def test_reuse_copies_cells_of_the_same_spec_from_another_sweep(tmp_path):
    log = tmp_path / "log.txt"
    first = [Cell(f"a{x}", COUNTED, {"log": str(log), "name": f"a{x}", "x": x}) for x in (1, 2)]
    run_sweep(first, tmp_path / "first", progress=False)
    # b1 has a1's spec under another id, b3 is new, b2 differs from a2 in one field
    second = [Cell("b1", COUNTED, first[0].spec), Cell("b2", COUNTED, {**first[1].spec, "x": 20}),
              Cell("b3", COUNTED, {"log": str(log), "name": "b3", "x": 3})]
    s = run_sweep(second, tmp_path / "second", reuse=[tmp_path / "first"], progress=False)
    assert s["reused"] == ["b1"] and sorted(s["done"]) == ["b2", "b3"] and runs(log) == {"a1": 1, "a2": 2, "b3": 1}
    assert s["results"] == {"b1": {"x2": 2}, "b2": {"x2": 40}, "b3": {"x2": 6}}
    record = json.loads((tmp_path / "second" / "cells" / "b1.json").read_text())
    assert record["id"] == "b1" and record["reused_from"].endswith("a1.json")
    assert set(s["reused_from"]) == {"b1"}
    again = run_sweep(second, tmp_path / "second", reuse=[tmp_path / "first"], progress=False)
    assert again["skipped"] == ["b1", "b2", "b3"] and not again["reused"] and not again["done"]
    assert again["reused_from"] == s["reused_from"]
    with pytest.raises(ValueError, match="reuse: .*nowhere.* is not a directory"):
        run_sweep(second, tmp_path / "third", reuse=[tmp_path / "nowhere"], progress=False)


def test_the_ray_executor_without_ray_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` does where it is not installed
    with pytest.raises(ImportError, match=r"pip install 'adajepa-mini\[ray\]'"):
        run_sweep([Cell("a", COUNTED, {})], tmp_path / "sweep", executor="ray", progress=False)
    assert not (tmp_path / "sweep").exists()


def test_the_archive_restores_finished_cells_on_a_fresh_checkout(tmp_path):
    log, out = tmp_path / "runs.log", tmp_path / "sweep"
    cells = [Cell(n, TRACED, {"name": n, "x": i + 1, "log": str(log)}) for i, n in enumerate("abc")]
    first = run_sweep(cells, out, workers=1, progress=False, only="[ab]", archive=True)
    assert sorted(p.name for p in (out / "archive").iterdir()) == ["a.json.gz", "b.json.gz"]
    shutil.rmtree(out / "cells")  # what a clone has: summary.json and the archive, no cells/
    second = run_sweep(cells, out, workers=1, progress=False, archive=True)
    assert second["restored"] == second["skipped"] == ["a", "b"] and second["done"] == ["c"]
    assert runs(log) == {"a": 1, "b": 1, "c": 1}  # nothing finished was computed again
    slim = second["results"]["a"]  # floats to 4 significant digits, no per-step states; flags and counts exact
    assert slim == {"value": 0.3333, "episodes": [{"success": True, "mpc_steps": 7, "steps": [{"plan_ms": 12.35}]}]}
    assert first["results"]["a"]["value"] == 1 / 3 and "state" in first["results"]["a"]["episodes"][0]["steps"][0]
    assert json.loads(gzip.decompress((out / "archive" / "c.json.gz").read_bytes()))["result"]["value"] == 1.0
    cells[0] = Cell("a", TRACED, {**cells[0].spec, "x": 10})  # an archived cell of another spec is not used
    shutil.rmtree(out / "cells")
    third = run_sweep(cells, out, workers=1, progress=False, archive=True)
    assert third["done"] == ["a"] and third["restored"] == ["b", "c"] and runs(log)["a"] == 2
    assert third["results"]["a"]["value"] == 10 / 3


def test_the_archive_pack_restores_and_is_reused_like_the_archive(tmp_path):
    from adajepa_mini.packs import ARCHIVE_PACK, pack_archive

    log, out = tmp_path / "runs.log", tmp_path / "sweep"
    cells = [Cell(n, TRACED, {"name": n, "x": i + 1, "log": str(log)}) for i, n in enumerate("ab")]
    first = run_sweep(cells, out, workers=1, progress=False, archive=True)
    assert pack_archive(out)[0] == 2 and not (out / "archive").exists() and (out / ARCHIVE_PACK).is_file()
    shutil.rmtree(out / "cells")  # a clone: summary.json and the pack
    second = run_sweep(cells, out, workers=1, progress=False, archive=True)
    assert second["restored"] == ["a", "b"] and not second["done"] and runs(log) == {"a": 1, "b": 1}
    assert second["results"]["a"]["episodes"] == [{"success": True, "mpc_steps": 7, "steps": [{"plan_ms": 12.35}]}]
    assert not (out / "archive").exists()  # a packed cell is not written loose again
    other = run_sweep([Cell("b2", TRACED, cells[1].spec)], tmp_path / "other", workers=1, progress=False,
                      reuse=[str(out)])
    assert other["reused"] == ["b2"] and runs(log) == {"a": 1, "b": 1}
    assert first["results"]["b"]["value"] == 2 / 3 and other["results"]["b2"]["value"] == 0.6667
