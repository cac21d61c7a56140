"""Where a sweep's cells run: a local pool of fresh worker processes or a Ray cluster. Each executor takes the
cells to run and ``attempt(cell, threads)`` (a module-level function returning the cell's outcome dict, as
:mod:`adajepa_mini.sweep`'s does) and yields ``(cell, outcome)`` as each finishes; a worker that dies gives
a failed outcome, an interruption ends the running cells. Imports nothing from the project.
"""
from __future__ import annotations

import multiprocessing
import signal
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Callable, Iterator

RAY_HINT = "pip install 'adajepa-mini[ray]' (or pip install ray)"


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which ends the workers


def _pool_context(modules: list[str]) -> multiprocessing.context.BaseContext:
    """Fresh worker processes, not forks of the caller (its threads and state stay its own): forked from a
    forkserver that imported ``modules`` (the attempt's, which imports torch, and the cells') once per calling
    process, where there is one (spawning imports them again in every worker, seconds each on a loaded
    machine), else spawned. Scripts that run a sweep need the usual ``if __name__ == "__main__":`` guard."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(modules)  # no effect once this process's forkserver runs
    return ctx


def local_outcomes(attempt: Callable[[Any, int], dict], todo: list, threads: int,
                   workers: int) -> Iterator[tuple[Any, dict]]:
    """(cell, outcome) as each finishes on a pool of ``workers`` fresh processes."""
    if not todo:
        return
    modules = sorted({c.fn.partition(":")[0] for c in todo})
    context = _pool_context([attempt.__module__, *modules])
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_ignore_sigint)
    try:
        futures = {pool.submit(attempt, c, threads): c for c in todo}
        for f in as_completed(futures):
            try:
                outcome = f.result()
            except Exception as e:  # the worker died (killed, out of memory): a failed cell
                outcome = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
            yield futures[f], outcome
    except BaseException:  # interrupted: end the running cells too (Python 3.11 has no terminate_workers)
        for p in list((getattr(pool, "_processes", None) or {}).values()):
            p.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown()


def import_ray() -> Any:
    try:
        import ray
    except ImportError as e:
        raise ImportError(f"executor 'ray' needs Ray, which is not installed: {RAY_HINT}") from e
    return ray


def ray_outcomes(attempt: Callable[[Any, int], dict], todo: list, threads: int,
                 address: str | None) -> Iterator[tuple[Any, dict]]:
    """(cell, outcome) as each finishes on Ray: each cell a task asking for ``threads`` CPUs (and a GPU if it
    needs one). Uses this process's Ray connection if there is one, else ``ray.init(address)``."""
    if not todo:
        return
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        ray.init(address=address)
    task = ray.remote(attempt)
    refs = {task.options(num_cpus=threads, num_gpus=1 if c.gpu else 0).remote(c, threads): c for c in todo}
    pending = list(refs)
    try:
        while pending:
            (ref,), pending = ray.wait(pending, num_returns=1)
            try:
                outcome = ray.get(ref)
            except Exception as e:  # the task's worker or node died: a failed cell
                outcome = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
            yield refs[ref], outcome
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
