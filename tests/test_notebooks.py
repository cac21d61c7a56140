"""The teaching notebooks (jupytext percent .py under notebooks/): paired .ipynb files, quick-mode runs.

Every ``NN_*.py`` has a stripped ``NN_*.ipynb`` beside it with the same cells (what JupyterLab opens on a
double-click); regenerate them after editing a .py with ``jupytext --update --to ipynb notebooks/[0-9]*.py``.
Each notebook runs in a fresh python3 kernel with ADAJEPA_QUICK=1, ADAJEPA_THREADS=1 and a shared
temporary ADAJEPA_NB_ROOT (so the quick-mode tiny model is trained once and reused); any cell error fails.
"""
from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("[0-9][0-9]_*.py"))
PAIRING = "ipynb,py:percent"
REGENERATE = "jupytext --update --to ipynb notebooks/[0-9]*.py"
TIMINGS: dict[str, float] = {}


def cells(nb) -> list[tuple[str, str]]:
    """(cell type, source) of every cell: what a .py and its paired .ipynb must agree on."""
    return [(c.cell_type, c.source) for c in nb.cells]


@pytest.fixture(scope="module")
def nb_env(tmp_path_factory):
    root = tmp_path_factory.mktemp("nb_root")
    old = {k: os.environ.get(k) for k in ("ADAJEPA_QUICK", "ADAJEPA_THREADS", "ADAJEPA_NB_ROOT", "MPLBACKEND")}
    os.environ.update(ADAJEPA_QUICK="1", ADAJEPA_THREADS="1", ADAJEPA_NB_ROOT=str(root), MPLBACKEND="Agg")
    yield root
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    if TIMINGS:
        sys.stderr.write("\nnotebook quick-mode seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in TIMINGS.items()) + "\n")


def test_notebooks_found():
    assert len(NOTEBOOKS) >= 7, NOTEBOOKS


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_has_a_stripped_paired_ipynb(path):
    ipynb = path.with_suffix(".ipynb")
    assert ipynb.exists(), f"{ipynb.name} is missing; make it with: {REGENERATE}"
    text, paired = jupytext.read(path), jupytext.read(ipynb)
    assert text.metadata["jupytext"]["formats"] == PAIRING, f"{path.name}'s header must pair it: formats {PAIRING}"
    assert paired.metadata["jupytext"]["formats"] == PAIRING
    assert cells(paired) == cells(text), f"{ipynb.name} differs from {path.name}; regenerate: {REGENERATE}"
    ran = [i for i, c in enumerate(paired.cells)
           if c.cell_type == "code" and (c.get("outputs") or c.get("execution_count") is not None)]
    assert not ran, (f"{ipynb.name} cells {ran} hold outputs; clear them (or regenerate without --update: "
                     f"jupytext --to ipynb notebooks/{path.name})")


def test_every_ipynb_has_its_py():
    orphans = [p.name for p in NOTEBOOK_DIR.glob("*.ipynb") if not p.with_suffix(".py").exists()]
    assert not orphans, f"notebooks without a .py source: {orphans}"


def test_opening_the_ipynb_in_jupyter_reads_the_py(tmp_path):
    """Jupyter (jupytext's contents manager) takes a paired notebook's cells from the .py, so an edited .py
    shows up when the .ipynb is opened, and the .py itself opens as a notebook too."""
    path = NOTEBOOKS[0]
    for f in (path, path.with_suffix(".ipynb"), NOTEBOOK_DIR / "jupytext.toml"):
        shutil.copy(f, tmp_path)
    with open(tmp_path / path.name, "a") as f:
        f.write('\n# %%\nprint("a cell added to the .py")\n')
    cm = jupytext.TextFileContentsManager(root_dir=str(tmp_path))
    opened = cm.get(path.with_suffix(".ipynb").name)
    assert opened["type"] == "notebook"
    assert cells(opened["content"]) == cells(jupytext.read(tmp_path / path.name))
    assert opened["content"].cells[-1].source == 'print("a cell added to the .py")'
    assert cm.get(path.name)["type"] == "notebook"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_in_quick_mode(path, nb_env):
    nb = jupytext.read(path)
    assert nb.cells and "QUICK" in "".join(c.source for c in nb.cells[:3]), "first cells must read ADAJEPA_QUICK"
    t0 = time.perf_counter()
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(nb_env)}})
    client.execute()  # raises CellExecutionError on any failing cell
    TIMINGS[path.stem] = time.perf_counter() - t0
