"""Where the planner's independent work runs: batches of registrations, physics drops.

The planner never starts processes itself; it hands an :class:`Executor` a function, the jobs and
the data every job shares (the search space's fields, the physics world: tens of MB), and gets
the results back in job order. :class:`LocalExecutor` runs them in this process or in local worker
processes that receive the shared data once each. Another backend (a Ray cluster: put the shared
data in the object store once, run one remote task per job) implements the same one method, and
the planner code does not change.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Protocol

from drystone.errors import InputError


class Executor(Protocol):
    """Runs ``function(job, **shared)`` for every job and yields the results in job order."""

    def map_shared(self, function: Callable[..., Any], jobs: Iterable[Any], shared: dict[str, Any]) -> Iterator[Any]:
        ...


class LocalExecutor:
    """This process (``workers=1``) or a pool of local processes, each sent ``shared`` once.

    ``function`` must be importable by name (a module-level function) for worker processes.
    """

    def __init__(self, workers: int | None = None) -> None:
        workers = (os.cpu_count() or 1) if workers is None else workers
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise InputError(f"workers must be an int >= 1, got {workers!r}")
        self.workers = workers

    def map_shared(self, function: Callable[..., Any], jobs: Iterable[Any], shared: dict[str, Any]) -> Iterator[Any]:
        jobs = list(jobs)
        if self.workers == 1 or len(jobs) <= 1:
            for job in jobs:
                yield function(job, **shared)
            return
        # forks, as on Linux before Python 3.14 (forkserver and spawn run the caller's main script
        # again in every worker)
        with ProcessPoolExecutor(max_workers=min(self.workers, len(jobs)), mp_context=multiprocessing.get_context("fork"),
                                 initializer=_receive, initargs=(function, shared)) as pool:
            yield from pool.map(_run, jobs)


_STATE: dict[str, Any] = {}


def _receive(function: Callable[..., Any], shared: dict[str, Any]) -> None:
    _STATE.update(function=function, shared=shared)


def _run(job: Any) -> Any:
    return _STATE["function"](job, **_STATE["shared"])
