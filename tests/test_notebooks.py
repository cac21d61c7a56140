"""Execute every teaching notebook (jupytext percent .py under notebooks/) in quick mode.

Each notebook runs in a fresh python3 kernel with ADAJEPA_QUICK=1, ADAJEPA_THREADS=1 and a shared
temporary ADAJEPA_NB_ROOT (so the quick-mode tiny model is trained once and reused); any cell error fails.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("[0-9][0-9]_*.py"))
TIMINGS: dict[str, float] = {}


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
def test_notebook_runs_in_quick_mode(path, nb_env):
    nb = jupytext.read(path)
    assert nb.cells and "QUICK" in "".join(c.source for c in nb.cells[:3]), "first cells must read ADAJEPA_QUICK"
    t0 = time.perf_counter()
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(nb_env)}})
    client.execute()  # raises CellExecutionError on any failing cell
    TIMINGS[path.stem] = time.perf_counter() - t0
