"""Wall time of every teaching notebook, executed top to bottom in full mode (or quick mode).

Usage: python benchmarks/notebook_times.py [--quick] [--only 03,05] [--out-dir runs/notebooks_executed]
Each notebook (jupytext percent .py) runs in a fresh python3 kernel with ADAJEPA_NB_ROOT=runs/notebooks
(shared, so the data and models a notebook makes are reused by the later ones, as for a student working
through them in order). Writes ``benchmarks/results/notebook_times[_quick].json`` (seconds and status
per notebook; a failing cell is recorded, not raised) and the executed ``.ipynb`` files under
--out-dir (git-ignored: outputs are never committed). The times the notebooks state at the top should
match these figures.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import jupytext
import nbclient
import nbformat
from tqdm import tqdm

from adajepa_mini.settings import set_threads
from common import report

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    set_threads()  # $ADAJEPA_THREADS or 1, as the CLI sets it (the kernels set their own)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="ADAJEPA_QUICK=1 (tiny sizes, as the test suite runs them)")
    p.add_argument("--only", default="", help="comma-separated notebook number prefixes (default: all)")
    p.add_argument("--out-dir", default=str(ROOT / "runs" / "notebooks_executed"), help="executed .ipynb go here")
    p.add_argument("--timeout", type=int, default=3600, help="seconds allowed per cell")
    args = p.parse_args()
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    paths = [q for q in sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.py")) if not only or q.name[:2] in only]
    nb_root = ROOT / "runs" / ("notebooks_quick" if args.quick else "notebooks")
    os.environ["ADAJEPA_NB_ROOT"] = str(nb_root)  # the kernel keeps its inline backend: figures are saved
    os.environ["ADAJEPA_QUICK"] = "1" if args.quick else "0"
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    nb_root.mkdir(parents=True, exist_ok=True)
    rows = {}
    for path in tqdm(paths, desc="notebooks", unit="nb"):
        nb = jupytext.read(path)
        t0 = time.perf_counter()
        status = "ok"
        try:
            nbclient.NotebookClient(nb, timeout=args.timeout, kernel_name="python3",
                                    resources={"metadata": {"path": str(nb_root)}}).execute()
        except Exception as e:  # noqa: BLE001 - record which cell failed and go on with the next notebook
            last = (str(e).strip().splitlines() or [""])[-1]
            status = f"{type(e).__name__}: {last[:300]}"
        seconds = time.perf_counter() - t0
        nbformat.write(nb, out_dir / f"{path.stem}.ipynb")
        rows[path.stem] = {"seconds": round(seconds, 1), "minutes": round(seconds / 60, 2), "status": status}
        tqdm.write(f"{path.stem}: {seconds / 60:.1f} min, {status}")
    report("notebook_times_quick" if args.quick else "notebook_times",
           {"mode": "quick" if args.quick else "full", "threads_env": os.environ.get("ADAJEPA_THREADS", "default"),
            "notebooks": rows, "total_minutes": round(sum(r["seconds"] for r in rows.values()) / 60, 2)})


if __name__ == "__main__":
    main()
