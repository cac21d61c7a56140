"""Sweep runner: a grid of independent cells run on a local process pool or a Ray cluster, each cell's result
written atomically the moment it finishes, so an interrupted sweep resumes without recomputing finished cells.

A cell is a unique id, the path of a function (``"package.module:function"``) and a JSON spec it is called
with; the function returns a JSON-serialisable result. :mod:`adajepa_mini.cells` has the project's cell
functions (``cells:evaluate_cell`` runs ``evaluate`` from an EvalConfig dict).

    grid = [Cell(f"{shape}-s{seed}", "adajepa_mini.cells:evaluate_cell",
                 {"eval": {"checkpoint": "m.pt", "shape": shape, "seeds": [seed]}})
            for shape in ("T", "L") for seed in (0, 1)]
    summary = run_sweep(grid, "results/my-grid")                                 # local pool
    summary = run_sweep(grid, "results/my-grid", "ray", ray_address="auto")      # a Ray cluster

A command that runs a grid (``experiment NAME``) adds the executor flags with :func:`add_sweep_arguments` and
passes :func:`sweep_options` of its parsed arguments to :func:`run_sweep`.

``out_dir`` holds ``cells/<id>.json`` ({id, fn, spec, result, wall_s}) per finished cell, ``cells/<id>.error.json``
({id, fn, spec, error, traceback}) per failed one, and ``summary.json``. A rerun skips every cell whose file
records the same fn and spec, recomputes one whose spec changed (and says so) and retries failed ones.
``reuse`` names other sweep directories: an unfinished cell whose fn and spec equal a finished cell's there is
copied from it (its record says ``reused_from``) instead of computed, so grids that share cells compute them once. A
failing cell does not stop the others; KeyboardInterrupt (Ctrl-C, or raised by a cell) stops the sweep and
keeps what finished. Results are the function's return value round-tripped through JSON, so a fresh result
equals one loaded from disk.

``cells/`` is working state (full traces, not committed). With ``archive=True`` each finished cell is also
written to ``archive/<id>.json.gz``: the record with its result slimmed by :func:`slim_result` (floats to 4
significant digits, no per-step ``state``); committed folders fold ``archive/`` into one ``archive.json.xz``
(:mod:`adajepa_mini.packs`), read the same way. A cell missing from ``cells/`` (a fresh checkout, another
machine) whose archived fn and spec match is restored from there instead of computed, so a grid too big for
one sitting accumulates across machines.

The pool and Ray executors are :mod:`adajepa_mini.sweep_executors`, the records on disk (cell files, the
archive, reuse) :mod:`adajepa_mini.sweep_records`; their public names are re-exported here.
"""
from __future__ import annotations

import argparse
import contextlib
import fnmatch
import importlib
import json
import os
import re
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from tqdm.auto import tqdm

from . import settings
from .config_cli import value_parser
from .packs import is_archived
from .storage import atomic_write_json
from .sweep_executors import RAY_HINT, import_ray, local_outcomes, ray_outcomes
from .sweep_records import (ARCHIVE_DIGITS, ARCHIVE_DROP, SUMMARY_FORMAT, check_reuse, is_sweep_dir,  # noqa: F401
                            open_sweep_dir, read_record, reusable_records, slim_result, write_archive)
from .validation import check_choice, check_number

EXECUTORS = ("local", "ray")
CELL_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._=,+-]{0,199}")
"""a cell id: a file name (letters, digits and ``._=,+-``, at most 200 characters)"""


@dataclass(frozen=True)
class Cell:
    """One independent task of a grid: ``fn(spec)`` returns its JSON-serialisable result."""

    id: str
    """unique in the grid; names the result file ``cells/<id>.json``"""
    fn: str
    """the function that runs it: ``"package.module:function"``"""
    spec: dict = field(default_factory=dict)
    """JSON-serialisable arguments (a config dict); a cell is deterministic given its spec"""
    gpu: bool = False
    """needs a GPU (Ray gives it ``num_gpus=1``; the local pool does not schedule GPUs)"""


def resolve_function(path: str) -> Callable[[dict], Any]:
    """The function a cell's ``fn`` names (``"package.module:function"``); ValueError if it cannot be found."""
    module, _, name = path.partition(":") if isinstance(path, str) else ("", "", "")
    if not module or not name:
        raise ValueError(f"cell fn must be 'package.module:function', got {path!r}")
    try:
        fn = getattr(importlib.import_module(module), name, None)
    except ImportError as e:
        raise ValueError(f"cell fn {path!r}: cannot import {module} ({e})") from e
    if not callable(fn):
        raise ValueError(f"cell fn {path!r}: {module} has no function {name!r}")
    return fn


def _canonical_json(cell_id: str, what: str, value: Any) -> Any:
    """``value`` round-tripped through JSON (tuples become lists), or a ValueError naming the cell."""
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueError(f"cell {cell_id!r}: its {what} is not JSON-serialisable ({e}); use dicts with string "
                         "keys, lists, strings, finite numbers, booleans and None") from None


def check_cells(cells: list[Cell]) -> list[Cell]:
    """The grid with each spec in canonical JSON form, after refusing a non-Cell, a bad or duplicate id, an fn
    that cannot be imported and a spec that is not JSON-serialisable."""
    if isinstance(cells, (str, bytes, dict)) or not hasattr(cells, "__iter__"):
        raise ValueError(f"cells must be a list of Cell, got {type(cells).__name__}")
    out, seen = [], set()
    for c in cells:
        if not isinstance(c, Cell):
            raise ValueError(f"cells must be Cell objects, got {c!r}")
        if not isinstance(c.id, str) or not CELL_ID.fullmatch(c.id) or c.id.endswith(".error"):
            raise ValueError(f"cell id {c.id!r}: must be 1-200 letters, digits or ._=,+- starting with a letter or "
                             "digit, not ending in '.error' (it names a file)")
        if c.id in seen:
            raise ValueError(f"cell id {c.id!r} appears more than once; every cell needs its own id")
        seen.add(c.id)
        resolve_function(c.fn)
        if not isinstance(c.spec, dict):
            raise ValueError(f"cell {c.id!r}: spec must be a dict, got {type(c.spec).__name__}")
        out.append(Cell(c.id, c.fn, _canonical_json(c.id, "spec", c.spec), bool(c.gpu)))
    return out


def run_cell(cell: Cell, threads: int | None = None) -> Any:
    """Run one cell here, in this process (what a worker does; also for re-running a single cell by hand):
    torch threads set to ``threads`` (``None``: ``$ADAJEPA_THREADS`` or 1), returns the result in JSON form."""
    settings.set_threads(threads)
    return _canonical_json(cell.id, "result", resolve_function(cell.fn)(cell.spec))


def _attempt(cell: Cell, threads: int) -> dict[str, Any]:
    """A worker's run of a cell: ``{"result", "wall_s"}``, or ``{"error", "traceback", "wall_s"}`` if it raised."""
    t0 = time.perf_counter()
    try:
        out = {"result": run_cell(cell, threads)}
    except Exception as e:  # a failing cell is recorded, the sweep goes on
        out = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
    return {**out, "wall_s": round(time.perf_counter() - t0, 3)}


def _record_of(record: dict | None, cell: Cell) -> bool:
    """Whether ``record`` is a finished record of ``cell`` (its fn and spec)."""
    return record is not None and record.get("fn") == cell.fn and record.get("spec") == cell.spec


def unfinished(cells: list[Cell], out_dir: str | Path, only: str | None = None) -> list[Cell]:
    """The cells of the grid that :func:`run_sweep` would run now in ``out_dir`` (``only`` as there): those with
    no finished record of the same fn and spec in ``cells/`` or ``archive/``."""
    out = Path(out_dir)

    def done(c: Cell) -> bool:
        return any(_record_of(read_record(out / sub / f"{c.id}{ext}"), c)
                   for sub, ext in (("cells", ".json"), ("archive", ".json.gz")))
    return [c for c in check_cells(cells) if (only is None or fnmatch.fnmatchcase(c.id, only)) and not done(c)]


def default_workers(n_cells: int, threads: int) -> int:
    """Local pool size: one worker per ``threads`` cores this process may use, at most one per cell."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(n_cells, cores // threads))


def _check_options(cells: list[Cell], executor: str, workers: int | None, ray_address: str | None,
                   threads: int | None, only: str | None) -> tuple[list[Cell], int | None, int]:
    """:func:`run_sweep`'s arguments checked before any work: (the checked grid, workers, threads)."""
    check_choice("executor", executor, EXECUTORS, kind="executor")
    if executor == "ray" and workers is not None:
        raise ValueError("workers: applies to executor 'local'; Ray runs as many cells at once as the cluster's "
                         "CPUs allow (set threads to give each cell more)")
    if executor == "local" and ray_address is not None:
        raise ValueError(f"ray_address={ray_address!r} needs executor 'ray' (valid executors: {', '.join(EXECUTORS)})")
    threads = settings.resolve_threads(threads)
    if workers is not None:
        workers = check_number("workers", workers, 1, None, integer=True)
    cells = check_cells(cells)
    if only is not None and not any(fnmatch.fnmatchcase(c.id, only) for c in cells):
        raise ValueError(f"only={only!r} matches none of the {len(cells)} cell ids (e.g. "
                         f"{', '.join(c.id for c in cells[:3])}); use a glob pattern such as '*-gd-*'")
    if executor == "ray":
        import_ray()  # the missing extra fails before any work
    return cells, workers, threads


def _settle(c: Cell, cell_dir: Path, archive_dir: Path | None, elsewhere: dict) -> tuple[dict | None, str | None]:
    """A cell's record before the run and how it stands: ``"skipped"`` (finished here; ``"restored"`` when read
    back from the archive now) or ``"reused"`` (copied now from a ``reuse`` directory), else None (to run)."""
    record = read_record(cell_dir / f"{c.id}.json")
    finished = _record_of(record, c)
    state = "skipped" if finished else None
    if archive_dir is not None and finished and not is_archived(archive_dir / f"{c.id}.json.gz"):
        write_archive(archive_dir / f"{c.id}.json.gz", record)
    elif archive_dir is not None and not finished:
        archived = read_record(archive_dir / f"{c.id}.json.gz")
        if _record_of(archived, c):
            record, state = archived, "restored"
            atomic_write_json(cell_dir / f"{c.id}.json", record)
    source = None if state else elsewhere.get(json.dumps([c.fn, c.spec], sort_keys=True))
    if source is not None:
        record, state = {**source[1], "id": c.id, "reused_from": str(source[0])}, "reused"
        atomic_write_json(cell_dir / f"{c.id}.json", record)
        if archive_dir is not None:
            write_archive(archive_dir / f"{c.id}.json.gz", record)
        (cell_dir / f"{c.id}.error.json").unlink(missing_ok=True)
    return record, state


def _plan(cells: list[Cell], out: Path, archive: bool, elsewhere: dict, only: str | None,
          summary: dict, results: dict) -> list[Cell]:
    """Fill ``summary``'s lists and ``results`` with what is finished already; returns the cells to run."""
    todo = []
    archive_dir = out / "archive" if archive else None
    for c in cells:
        record, state = _settle(c, out / "cells", archive_dir, elsewhere)
        if state is not None:
            results[c.id] = record["result"]
            summary["reused" if state == "reused" else "skipped"].append(c.id)
            if state == "restored":
                summary["restored"].append(c.id)
            if "wall_s" in record:
                summary["cell_wall_s"][c.id] = record["wall_s"]
            if "reused_from" in record:
                summary["reused_from"][c.id] = record["reused_from"]
        elif only is not None and not fnmatch.fnmatchcase(c.id, only):
            summary["not_run"].append(c.id)
        else:
            if record is not None:
                summary["changed"].append(c.id)
                print(f"sweep: cell {c.id}: its spec or fn changed since cells/{c.id}.json was written; recomputing",
                      file=sys.stderr)
            todo.append(c)
    return todo


def _keep(c: Cell, outcome: dict, out: Path, archive: bool, summary: dict, results: dict) -> None:
    """Write a cell's outcome the moment it arrives: its record, or its error record, and the summary's."""
    cell_dir = out / "cells"
    record = {"id": c.id, "fn": c.fn, "spec": c.spec, **outcome}
    summary["cell_wall_s"][c.id] = outcome["wall_s"]
    if "error" in outcome:
        atomic_write_json(cell_dir / f"{c.id}.error.json", record)
        summary["failed"].append(c.id)
        summary["errors"][c.id] = outcome["error"]
        return
    atomic_write_json(cell_dir / f"{c.id}.json", record)
    if archive:
        write_archive(out / "archive" / f"{c.id}.json.gz", record)
    (cell_dir / f"{c.id}.error.json").unlink(missing_ok=True)
    results[c.id] = outcome["result"]
    summary["done"].append(c.id)


def _start(todo: list[Cell], executor: str, workers: int | None, threads: int, ray_address: str | None,
           summary: dict) -> Iterator[tuple[Cell, dict]]:
    """The cells' outcomes as they finish on the executor (its pool size or address noted in ``summary``)."""
    if executor == "local":
        summary["workers"] = workers or default_workers(len(todo), threads)
        return local_outcomes(_attempt, todo, threads, summary["workers"])
    summary["ray_address"] = ray_address
    return ray_outcomes(_attempt, todo, threads, ray_address)


def run_sweep(cells: list[Cell], out_dir: str | Path, executor: str = "local", workers: int | None = None,
              ray_address: str | None = None, threads: int | None = None, progress: bool = True,
              only: str | None = None, reuse: list[str | Path] | None = None,
              archive: bool = False) -> dict[str, Any]:
    """Run every cell of the grid not already finished in ``out_dir`` (see the module docstring); returns the
    summary (also written to ``out_dir/summary.json``) plus ``results``: {id: result} of every finished cell,
    in grid order.

    Args:
        cells: the grid (unique ids; checked before any work, as are the other arguments).
        out_dir: the sweep's directory (created; an existing one must be empty or a sweep's).
        executor: ``"local"`` (a process pool) or ``"ray"``.
        workers: local pool size (default :func:`default_workers`: cores // threads, at most one per cell).
        ray_address: the Ray cluster (``"auto"``, ``"ray://host:10001"``; default: this process's Ray
            connection, else a new local instance).
        threads: torch threads per cell (default ``$ADAJEPA_THREADS`` or 1); a Ray task asks for that many CPUs.
        progress: show a progress bar over the cells.
        only: run only the unfinished cells whose id matches this glob pattern (``"*-gd-*"``); the others are
            listed as ``not_run`` (finished ones are still loaded), so a grid can be run a slice at a time.
        reuse: other sweep directories whose finished cells of the same fn and spec are copied, not computed.
        archive: keep a slim gzipped copy of every finished cell in ``out_dir/archive/`` and restore cells
            missing from ``cells/`` from it (see the module docstring).

    The summary lists the ids ``done`` (computed now), ``skipped`` (finished before, same spec; ``restored``:
    those of them read back from the archive now), ``changed`` (recomputed because the spec changed),
    ``reused`` (copied from a ``reuse`` directory now), ``failed`` (``errors``: id -> message), ``not_run``
    (left out by ``only``); ``reused_from`` (id -> source file of every finished cell that is a copy, made
    now or before), ``cell_wall_s`` of every finished cell (a loaded one's from its record, so a rerun keeps
    the timings), and the sweep's ``wall_s``; ``interrupted`` is true when it was stopped. Failures are also
    printed at the end; they do not raise.
    """
    cells, workers, threads = _check_options(cells, executor, workers, ray_address, threads, only)
    elsewhere = reusable_records([d for d in reuse or [] if Path(d).resolve() != Path(out_dir).resolve()])
    out = open_sweep_dir(out_dir)
    t0, results = time.perf_counter(), {}
    summary: dict[str, Any] = {"format": SUMMARY_FORMAT, "executor": executor, "threads": threads,
                               "cells": len(cells), "done": [], "skipped": [], "restored": [], "reused": [],
                               "changed": [], "reused_from": {}, "failed": [], "errors": {}, "not_run": [],
                               "cell_wall_s": {}, "interrupted": False}
    todo = _plan(cells, out, archive, elsewhere, only, summary, results)
    outcomes = _start(todo, executor, workers, threads, ray_address, summary)
    bar = tqdm(total=len(cells) - len(summary["not_run"]), initial=len(summary["skipped"]) + len(summary["reused"]),
               desc="sweep", unit="cell", disable=not progress)
    try:
        with contextlib.closing(outcomes):
            for c, outcome in outcomes:
                _keep(c, outcome, out, archive, summary, results)
                bar.update(1)
                bar.set_postfix(failed=len(summary["failed"]))
    except BaseException:
        summary["interrupted"] = True
        raise
    finally:
        bar.close()
        summary["wall_s"] = round(time.perf_counter() - t0, 3)
        atomic_write_json(out / "summary.json", summary)
        for cid in summary["failed"]:
            print(f"sweep: cell {cid} failed: {summary['errors'][cid]} (traceback: {out / 'cells' / cid}.error.json)",
                  file=sys.stderr)
    return {**summary, "results": {c.id: results[c.id] for c in cells if c.id in results}}


def add_sweep_arguments(p: argparse.ArgumentParser) -> None:
    """Add a grid command's executor flags: ``--workers N`` (local pool size), ``--ray-address ADDRESS`` and
    ``--reuse DIR [DIR ...]``."""
    p.add_argument("--workers", type=value_parser(int), default=None, metavar="N",
                   help="cells run at once on this machine (default: cores // threads, at most one per cell)")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS",
                   help="run the grid on a Ray cluster instead: its address, 'auto' (the cluster this machine "
                        f"belongs to) or 'local' (a new local instance); needs {RAY_HINT}")
    p.add_argument("--reuse", nargs="+", default=None, metavar="DIR",
                   help="other sweep directories (results/NAME): a cell with the same function and spec finished "
                        "there is copied instead of computed")


def sweep_options(args: argparse.Namespace) -> dict[str, Any]:
    """:func:`run_sweep`'s ``executor``, ``workers``, ``ray_address`` and ``reuse`` from :func:`add_sweep_arguments`'
    flags."""
    return {"executor": "ray" if args.ray_address else "local", "workers": args.workers,
            "ray_address": args.ray_address, "reuse": args.reuse}
