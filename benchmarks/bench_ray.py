"""Ray against the local pool: evaluation wall time, and training rollouts in Ray actors.

- Evaluation (``eval --ray`` against ``eval``): the same small workload (the shipped
  policy on 8 tasks of S1, fast backend) through :func:`services.evaluate.evaluate`,
  once on the local pool of 2 processes, once as Ray tasks on a local runtime of 2
  CPUs; ratio = pool time / Ray time (aim >= 0.9x: the engine must not cost what it
  saves). Timed in alternating rounds, each side's median (the machine's load drifts).
  Ray's first round on a fresh runtime (its workers import the stack: what one
  ``eval --ray`` command pays) and the runtime's start are reported apart, and the two
  paths' results are checked to be identical.
- Rollouts: the vectorised environments of a training run (8 route-less envs, as
  ``train``'s default) stepped here in one ``FastVecNav``, against 2 Ray actors of 4 envs
  each stepped from here (the learner's side: actions out, observations and infos
  back, every step); and one SAC update of the default size on one thread (the
  trainer's), which says what share of a training step the envs are at all.
"""

from __future__ import annotations

import importlib
import json
import statistics
import time

import numpy as np
import torch

from benchmarks.bench_policy import _ours_updater
from benchmarks.common import table
from services.common import cluster
from services.common.robot import default_robot
from services.evaluate import EvalConfig, evaluate, trials_json
from services.task.vector import FastVecNav, PoolConfig, layout_pool

WORKERS = 2  # the local pool's processes and the local runtime's CPUs (this machine's cores)
ENVS, ACTORS = 8, 2  # a training run's envs (TrainConfig.envs), split over this many actors


def _workload(trials: int) -> dict:
    return dict(method="proposed", scenarios=["S1"], trials=trials, seed=0, cfg=EvalConfig(backend="fast"),
                progress=False)


def _timed(fn) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def _eval_figures(executor, trials: int, rounds: int) -> dict:
    """Pool against Ray, on ``executor``'s fresh runtime: its first round apart, then alternating rounds."""
    work = _workload(trials)
    cold, _ = _timed(lambda: evaluate(**work, executor=executor))
    local_s, ray_s, same = [], [], True
    for _ in range(rounds):
        t, local_out = _timed(lambda: evaluate(**work, workers=WORKERS))
        local_s.append(t)
        t, ray_out = _timed(lambda: evaluate(**work, executor=executor))
        ray_s.append(t)
        same &= json.dumps(ray_out[0]) == json.dumps(local_out[0]) and trials_json(ray_out[1]) == trials_json(local_out[1])
    local, ray = statistics.median(local_s), statistics.median(ray_s)
    return {"eval_trials": trials, "eval_rounds": rounds, "eval_local_s": local, "eval_ray_s": ray,
            "eval_ray_vs_local": local / ray, "eval_ray_first_s": cold, "eval_ray_first_vs_local": local / cold,
            "eval_identical": bool(same), "eval_local_rounds_s": local_s, "eval_ray_rounds_s": ray_s}


class Rollouts:
    """A share of a training run's envs in a Ray actor: steps them on the learner's actions."""

    def __init__(self, envs: int, seed: int):
        pool = layout_pool(default_robot(), PoolConfig(layouts=8, tasks_per_layout=4, seed=seed), progress=False)
        self.env = FastVecNav(envs, pool=pool, seed=seed)
        self.env.reset()

    def step(self, act: np.ndarray):
        return self.env.step(act)


def _rollout_figures(steps: int) -> dict:
    """One vector env here against ``ACTORS`` actors stepped from here (a runtime is up)."""
    import ray

    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (steps + 5, ENVS, 3)).astype(np.float32)
    here = Rollouts(ENVS, 0)
    for a in acts[:5]:
        here.step(a)
    local, _ = _timed(lambda: [here.step(a) for a in acts[5:]])
    share = ENVS // ACTORS
    actors = [ray.remote(num_cpus=1)(Rollouts).remote(share, k) for k in range(ACTORS)]

    def step(a):
        return ray.get([w.step.remote(a[k * share:(k + 1) * share]) for k, w in enumerate(actors)])

    for a in acts[:5]:
        step(a)
    remote, _ = _timed(lambda: [step(a) for a in acts[5:]])
    for w in actors:
        ray.kill(w)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the trainer's (TrainConfig.threads)
    update = _ours_updater()
    n = max(5, steps // 10)
    update_s, _ = _timed(lambda: update(n))
    torch.set_num_threads(threads)
    step_local, step_remote, upd = local / steps, remote / steps, update_s / n
    return {"rollout_steps": steps, "rollout_local_steps_per_s": ENVS / step_local,
            "rollout_actors_steps_per_s": ENVS / step_remote, "rollout_actors_vs_local": step_local / step_remote,
            "rollout_local_step_ms": 1e3 * step_local, "rollout_actors_step_ms": 1e3 * step_remote,
            "sac_update_ms": 1e3 * upd, "env_share_of_train_step": step_local / (step_local + upd)}


def measure(quick: bool = False) -> dict:
    importlib.import_module("services.policy.networks")  # torch here, as `swervenav eval` has it when it forks
    t0 = time.perf_counter()
    with cluster.runtime(None, num_cpus=WORKERS) as executor:
        start = time.perf_counter() - t0
        figures = _eval_figures(executor, trials=4 if quick else 8, rounds=1 if quick else 3)
        figures.update(_rollout_figures(steps=50 if quick else 300))
    figures["ray_start_s"] = start
    figures["eval_command_vs_local"] = figures["eval_local_s"] / (start + figures["eval_ray_first_s"])
    return figures


def render(f: dict) -> str:
    n = f"{f['eval_trials']} trials"
    rows = [
        (f"eval, {n} [s] (median of {f['eval_rounds']})", f"{f['eval_ray_s']:.2f} (Ray, 2 CPUs)",
         f"{f['eval_local_s']:.2f} (pool, 2 processes)", f"{f['eval_ray_vs_local']:.2f}x"),
        (f"eval, {n}, fresh runtime [s]", f"{f['eval_ray_first_s']:.2f} (+ {f['ray_start_s']:.1f} start)",
         f"{f['eval_local_s']:.2f}", f"{f['eval_ray_first_vs_local']:.2f}x "
         f"({f['eval_command_vs_local']:.2f}x with the start)"),
        ("same results", "yes" if f["eval_identical"] else "NO", "", ""),
        (f"rollouts, {ENVS} envs [steps/s]", f"{f['rollout_actors_steps_per_s']:.0f} ({ACTORS} Ray actors)",
         f"{f['rollout_local_steps_per_s']:.0f} (in process)", f"{f['rollout_actors_vs_local']:.2f}x"),
        ("envs' share of a train step", f"{100 * f['env_share_of_train_step']:.0f} %",
         f"SAC update {f['sac_update_ms']:.1f} ms", ""),
    ]
    return table(rows, "swervenav bench ray (local Ray runtime on 127.0.0.1 against the local pool)")
