"""The house rules that code can check: no side effects at import, the planner and the adapter import
nothing from the project, no private names imported across modules, the shipped bundle found through
the package."""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

from adajepa_mini.model import ModelConfig

from adajepa_mini.shipped import (ShippedBundle, decoder_beside, default_goal_source, load_shipped, shipped_dir,
                                  shipped_names)

PACKAGE = Path(__file__).resolve().parents[1] / "adajepa_mini"


def imports(path: Path) -> list[tuple[str, int, list[str]]]:
    """(module, relative level, imported names) of every import statement in a file."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(a.name, 0, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            out.append((node.module or "", node.level, [a.name for a in node.names]))
    return out


def test_importing_the_package_leaves_torch_threads_alone():
    code = ("import os, torch; n = torch.get_num_threads(); os.environ['ADAJEPA_THREADS'] = str(n + 1); "
            "import adajepa_mini, adajepa_mini.adaptation, adajepa_mini.evaluation; "
            "print(torch.get_num_threads() == n)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True", out.stderr


@pytest.mark.parametrize("path", [PACKAGE / "planning.py", *sorted((PACKAGE / "adaptation").glob("*.py"))],
                         ids=lambda p: p.name)
def test_planner_and_adapter_import_nothing_from_the_project(path):
    inside_package = path.parent.name == "adaptation"
    for module, level, _ in imports(path):
        assert not module.startswith("adajepa_mini"), (path.name, module)
        assert level == 0 or (inside_package and level == 1), (path.name, module, level)  # only siblings


def test_no_private_name_is_imported_across_modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        for module, level, names in imports(path):
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            assert not (private and (level or module.startswith("adajepa_mini"))), (path.name, module, private)


def test_the_shipped_bundle_is_found_through_the_package():
    assert shipped_dir() == PACKAGE / "checkpoints"
    assert "pusht" in shipped_names() and not any(n.endswith("_decoder") for n in shipped_names())
    b = ShippedBundle("pusht")
    assert b.exists() and b.decoder.is_file() and b.goals.is_file()
    assert decoder_beside(b.checkpoint) == b.decoder
    model, payload, decoder, goals = load_shipped("pusht")
    # the recorded config is the model's (fields newer than the file, e.g. positions, take their defaults)
    assert decoder is not None and goals == str(b.goals) and ModelConfig.from_dict(payload["model_config"]) == model.cfg
    with pytest.raises(FileNotFoundError, match="pusht"):  # the message lists what ships
        load_shipped("no_such_model")


def test_the_pointmaze_bundle_ships_without_decoder_or_goal_set():
    """PointMaze goals come from the goal generators, and its decoder is not shipped: the bundle loads
    with neither, and evaluation takes its goals from the generators, not a dataset that is not here."""
    b = ShippedBundle("pointmaze")
    assert b.exists() and b.summary.is_file() and not b.decoder.exists() and not b.goals.exists()
    model, payload, decoder, goals = load_shipped("pointmaze")
    assert decoder is None and goals is None and "layouts" in payload["dataset"] and "optimizer" not in payload
    assert json.loads(b.summary.read_text())["recipe"] == "pointmaze"
    assert default_goal_source(str(b.checkpoint), payload) is None
    pushobj = load_shipped("pusht").payload  # a PushObj checkpoint still takes its shipped goal set
    assert default_goal_source(str(ShippedBundle("pusht").checkpoint), pushobj) == str(ShippedBundle("pusht").goals)
