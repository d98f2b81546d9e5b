"""Jobs mapped over worker processes, in order, or in this process for one worker."""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

import torch


class ordered_map:
    """``with ordered_map(n) as run_map``: ``run_map(f, jobs)`` maps ``f`` over ``jobs`` in
    ``n`` processes (one torch thread each), results in the jobs' order; in this process
    for ``n`` = 1."""

    def __init__(self, workers: int):
        self.workers = workers
        self.ex = None

    def __enter__(self):
        if self.workers <= 1:
            return lambda f, jobs: map(f, jobs)
        self.ex = ProcessPoolExecutor(self.workers, initializer=_one_thread)
        return lambda f, jobs: self.ex.map(f, jobs)

    def __exit__(self, *exc) -> None:
        if self.ex is not None:
            self.ex.shutdown()


def _one_thread() -> None:
    torch.set_num_threads(1)
