"""Where the jobs of a command that fans out run: here, in a local process pool, or on Ray.

An executor is anything with ``map(fn, items)`` that yields ``fn(item)`` for each item
in the order given, as :meth:`concurrent.futures.Executor.map` does. The evaluation
(one job per scenario x task x method) and the training sweeps (one job per run) take
one, so the jobs, the order their results come back in and the reduction of those
results are the same code whichever executor ran them: :class:`Serial` (this process),
a :class:`~concurrent.futures.ProcessPoolExecutor` (:func:`local`), or
:class:`services.common.cluster.RayExecutor` (``--ray``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from typing import Protocol, TypeVar

T = TypeVar("T")
R = TypeVar("R")


class Executor(Protocol):
    def map(self, fn: Callable[[T], R], items: Iterable[T], /) -> Iterator[R]:
        """``fn(item)`` for each item, in the items' order."""
        ...


class Serial:
    """One job after another in this process (one worker, or a single job: no pool to start)."""

    def map(self, fn: Callable[[T], R], items: Iterable[T], /) -> Iterator[R]:
        return map(fn, items)


@contextmanager
def local(workers: int, jobs: int) -> Iterator[Executor]:
    """A pool of ``workers`` processes for ``jobs`` jobs, or :class:`Serial` where a pool
    would not pay (one worker or one job); the pool is shut down on exit."""
    if workers > 1 and jobs > 1:
        with ProcessPoolExecutor(workers) as pool:
            yield pool
    else:
        yield Serial()
