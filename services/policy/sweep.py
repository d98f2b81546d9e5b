"""Training sweeps: several runs (seeds, ablation variants), one job per run, on an executor.

``train --seeds 0,1,2`` and ``ablation`` hand their runs to :func:`sweep`, which runs
them on an executor (:mod:`services.common.fanout`): one after another here by
default, or as Ray tasks (``--ray``), the same job either way, so a run's artefacts
are the same whichever ran it. A run writes into its directory on the driver's disk.
Under Ray a run that lands on another node trains in a temporary directory there and
sends its files back (:class:`RunResult`), so no shared filesystem is needed.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from services.common import atomic
from services.common.fanout import Executor, Serial


@dataclass(frozen=True)
class RunJob:
    """One training run: its config (``TrainConfig.to_dict()``, plain data) and directory."""

    config: dict
    out: str  # the run directory, absolute, on the driver's disk
    progress: bool = False  # the trainer's own progress bar (a run in this process only)
    home: str | None = None  # the driver's Ray node; a run on another node sends its files back


@dataclass
class RunResult:
    summary: dict  # Trainer.run()'s
    files: dict[str, bytes] | None = None  # the run directory's files by relative path (from another node)


def train_run(job: RunJob) -> RunResult:
    """Train one run (in a Ray worker or here): into ``job.out`` where that is this node's
    disk, else into a temporary directory whose files come back with the result."""
    from services.policy.train import Trainer, TrainConfig  # torch: in the process that trains

    cfg = TrainConfig.from_dict(job.config)
    if job.home is None or job.home == _node():
        return RunResult(Trainer(cfg, job.out, progress=job.progress).run())
    with tempfile.TemporaryDirectory(prefix="swervenav-run-") as tmp:
        summary = Trainer(cfg, tmp, progress=False).run()
        root = Path(tmp)
        return RunResult(summary, {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()})


def _node() -> str:
    from services.common.cluster import node_id  # Ray: a run with a home runs under Ray

    return node_id()


def land(result: RunResult, job: RunJob) -> dict:
    """Write a run's files that came back from another node into ``job.out``; its summary."""
    for rel, data in (result.files or {}).items():
        path = Path(job.out) / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic.write_bytes(path, data)
    return result.summary


def sweep(jobs: list[RunJob], executor: Executor | None = None, progress: bool = True) -> list[dict]:
    """Run ``jobs`` on ``executor`` (default: one after another here); their summaries, in order.

    A bar counts the finished runs; a run in this process also shows the trainer's own.
    """
    executor = executor or Serial()
    home = getattr(executor, "home", None)  # Ray's executor: the driver's node
    jobs = [replace(j, out=str(Path(j.out).resolve()), home=home, progress=progress and home is None) for j in jobs]
    summaries: list[dict] = []
    bar = tqdm(total=len(jobs), desc="runs", disable=not progress, dynamic_ncols=True)
    for job, result in zip(jobs, executor.map(train_run, jobs)):
        summaries.append(land(result, job))
        bar.update(1)
        bar.set_postfix(sr100=f"{np.mean([s['success_last100'] for s in summaries]):.2f}")
    bar.close()
    return summaries
