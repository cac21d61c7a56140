"""A non-editable install (a wheel built from a copy of the sources) ships the manifested checkpoints and
finds them through the package, from any working directory: the viewer's modules, the notebooks' helpers
and ``evaluate`` with a shipped checkpoint work from it. Offline: no downloads, no build isolation."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHECK = textwrap.dedent("""
    import importlib.resources, sys
    from pathlib import Path
    import adajepa_mini
    from adajepa_mini.checkpoint import load_checkpoint

    assert Path(adajepa_mini.__file__).resolve().is_relative_to(Path(sys.argv[1]).resolve()), adajepa_mini.__file__
    shipped = importlib.resources.files("adajepa_mini") / "checkpoints"
    for setting in ("pusht", "pushobj"):
        for name in (f"{setting}.pt", f"{setting}_decoder.pt", f"{setting}_test.npz", f"{setting}.json"):
            assert (shipped / name).is_file(), name
    with importlib.resources.as_file(shipped / "pusht.pt") as path:
        model, payload = load_checkpoint(path)
    print("loaded", type(model).__name__, payload["format"])
    from adajepa_mini.shipped import load_shipped
    model, payload, decoder, goals = load_shipped("pusht")  # the one owner of the bundle finds it too
    assert decoder is not None and Path(goals).resolve().is_relative_to(Path(sys.argv[1]).resolve()), goals
    import json
    manifest = json.loads((shipped / "MANIFEST.json").read_text())
    assert all((shipped / e["file"]).is_file() for e in manifest["shipped"]), "a manifested file is not in the wheel"

    import viewer.app, viewer.bundle  # the viewer's modules import from the install
    assert Path(viewer.bundle.DEFAULT_CHECKPOINT).resolve().is_relative_to(Path(sys.argv[1]).resolve())
    from adajepa_mini import notebook  # outside a checkout: the notebooks' root is the working directory
    assert notebook.REPO == Path.cwd().resolve() and notebook.result_tables("*.md") == []
    nm = notebook.notebook_model(False)
    assert nm.source == "shipped checkpoint pusht.pt" and Path(nm.checkpoint).resolve().is_relative_to(
        Path(sys.argv[1]).resolve()), nm
""")
EVALUATE = ["-m", "adajepa_mini", "--threads", "1", "evaluate", "--checkpoint", "CHECKPOINT", "--planner", "gd",
            "--episodes", "1", "--seeds", "0", "--max-steps", "1", "--out", "ev.json", "--quiet"]


def test_non_editable_install_ships_and_loads_the_default_checkpoints(tmp_path):
    src, site = tmp_path / "src", tmp_path / "site"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    for package in ("adajepa_mini", "viewer"):  # a copy: the build writes build/ and *.egg-info beside the sources
        shutil.copytree(REPO / package, src / package, ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                    "--no-index", "--target", str(site), str(src)], check=True, timeout=120)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "ADAJEPA_THREADS": "1"}
    run = subprocess.run([sys.executable, "-c", CHECK, str(site)], cwd=elsewhere, env=env, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "loaded WorldModel adajepa_mini.checkpoint" in run.stdout
    checkpoint = str(site / "adajepa_mini" / "checkpoints" / "pusht.pt")  # evaluate with a shipped checkpoint
    run = subprocess.run([sys.executable, *[checkpoint if a == "CHECKPOINT" else a for a in EVALUATE]],
                         cwd=elsewhere, env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert json.loads((elsewhere / "ev.json").read_text())["n_episodes"] == 1
