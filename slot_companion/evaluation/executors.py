"""Where evaluation cells run: this process, a local process pool, or a Dask distributed cluster.

One interface: ``run_all(fn, jobs, executor, progress)`` returns ``fn(job)`` for each job, in the
jobs' order, whatever order they finish in. ``fn`` and the jobs must be picklable (top-level
functions, frozen dataclasses). Local workers are spawned (not forked): each builds its own
solvers, so a run's result does not depend on which worker ran it.

- :class:`LocalExecutor` (``--jobs N``): N = 1 runs in this process; N > 1 a spawn process pool.
- :class:`DaskExecutor` (``--scheduler ADDRESS``): ``distributed.Client(ADDRESS)``, the optional
  ``dask[distributed]`` extra; the workers need slot-companion installed.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed


class ExecutorError(RuntimeError):
    """The executor could not be set up (no dask, no scheduler at that address)."""


class LocalExecutor:
    def __init__(self, jobs: int | None = None) -> None:
        self.jobs = max(1, int(jobs if jobs is not None else (os.cpu_count() or 1)))

    def map_unordered(self, fn: Callable, items: Sequence):
        """Yield (index, result) as each finishes."""
        if self.jobs == 1 or len(items) <= 1:
            for i, item in enumerate(items):
                yield i, fn(item)
            return
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(self.jobs, len(items)), mp_context=ctx) as pool:
            futures = {pool.submit(fn, item): i for i, item in enumerate(items)}
            for fut in as_completed(futures):
                yield futures[fut], fut.result()

    def close(self) -> None:
        pass


class DaskExecutor:
    def __init__(self, address) -> None:
        """``address``: a scheduler address (``tcp://host:8786``) or an existing ``distributed`` cluster."""
        try:
            from distributed import Client
        except ImportError as exc:
            raise ExecutorError("--scheduler needs the optional extra: pip install 'slot-companion[dask]'") from exc
        try:
            self.client = Client(address, timeout="5s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise ExecutorError(f"cannot reach the Dask scheduler {address}: {exc}") from exc

    def map_unordered(self, fn: Callable, items: Sequence):
        from distributed import as_completed as dask_as_completed

        futures = self.client.map(fn, list(items), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in dask_as_completed(futures):
            yield index[fut.key], fut.result()

    def close(self) -> None:
        self.client.close()


def make_executor(jobs: int | None = None, scheduler=None):
    """A :class:`DaskExecutor` when ``scheduler`` is given, else a :class:`LocalExecutor`."""
    return DaskExecutor(scheduler) if scheduler else LocalExecutor(jobs)


def run_all(fn: Callable, items: Sequence, executor, progress: bool = False, title: str = "cells") -> list:
    """``[fn(item) for item in items]`` on ``executor``, in order; a progress bar on stderr if ``progress``."""
    results: list = [None] * len(items)
    if not progress:
        for i, r in executor.map_unordered(fn, items):
            results[i] = r
        return results
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=Console(stderr=True)) as bar:  # fmt: skip
        task = bar.add_task(title, total=len(items))
        for i, r in executor.map_unordered(fn, items):
            results[i] = r
            bar.advance(task)
    return results
