"""The checkpoint manifest: every shipped file listed with its sha256, size and recipe; nothing else ships."""
from __future__ import annotations

import json
import shlex
import subprocess
from pathlib import Path

import pytest

from adajepa_mini.manifest import MANIFEST, build_manifest
from adajepa_mini.recipes import RECIPES

REPO = Path(__file__).resolve().parents[1]
FOLDER = REPO / "adajepa_mini" / "checkpoints"
MANIFESTED = json.loads((FOLDER / MANIFEST).read_text())


def test_the_manifest_matches_the_shipped_files():
    assert MANIFESTED == build_manifest(FOLDER), "rewrite it: python -m adajepa_mini.manifest"
    for entry in MANIFESTED["shipped"] + MANIFESTED["on_demand"]:
        words = shlex.split(entry["recipe"])
        assert words[:4] == ["python", "-m", "adajepa_mini", "recipe"] and words[4] in RECIPES and "--ship" in words


def test_only_the_manifested_checkpoints_are_committed():
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    tracked = set(subprocess.run(["git", "ls-files", "adajepa_mini/checkpoints"], cwd=REPO, capture_output=True,
                                 text=True, check=True).stdout.split())
    listed = {f"adajepa_mini/checkpoints/{e['file']}" for e in MANIFESTED["shipped"]}
    records = {f"adajepa_mini/checkpoints/{e['record']}" for e in MANIFESTED["on_demand"]}
    assert tracked == listed | records | {f"adajepa_mini/checkpoints/{MANIFEST}"}
