"""Evaluation that reproduces the method's table: PP, AS, PE, SR per scenario and method.

One trial = one scenario task driven end to end:

1. A* (:class:`services.planner.astar.GlobalPlanner`) plans the start-goal path on
   the inflated grid; its length L* is the reference of path efficiency.
2. Long-route mode, always on: a :class:`WaypointFollower` hands the local layer a
   goal ``lookahead`` (2 m) ahead along the path, waypoint after waypoint, since the
   shipped policy was trained on goals up to 2.5 m away and the tasks are 5-20 m long.
3. The local layer (``proposed``: the shipped SAC policy; ``pure``: a pure-DRL policy;
   ``dwa``/``teb``) gives a body twist, the fuzzy controller (with its transition
   supervisor) the wheel commands - except ``pure``, whose actions are the wheels.
   ``--shield`` puts :class:`services.planner.shield.SafetyShield` between ``proposed``
   and the fuzzy controller (a safety layer the method does not have; ``--shield dwa``:
   DWA drives for a while wherever the policy's command fails its check).
4. The world (pybullet by default, or the fast backend) steps at 10 Hz.

Metrics (the method's definitions):

- SR: arrived within 0.2 m of the goal without collision before the time limit
  T = 20 s + 4 s/m * L* (twice the time at 0.5 m/s, plus a start-up allowance), and
  came to rest there (below).
- The final approach: after arriving, the docking controller (services/planner/dock.py,
  not the method's) translates the robot onto the goal for up to 3 s or until within
  0.05 m, then a zero command brakes it to rest (< 0.01 m/s on every axis, at most
  2 s), still without collision. A robot that rests outside 0.2 m has overshot (a
  failure, counted apart). ``dock_time`` 0: it brakes on arrival.
- PP: final position error [m] at rest, over successful trials.
- AS: travelled distance / time to arrival [m/s]; PE: L* / travelled distance to
  arrival [%] (over successful trials).
- drag: mean per-step robot drag [m/s] (kinematics.total_drag of the measured
  wheels); jerk: mean |d a / dt| of the body [m/s^3]; modes: share of steps per mode;
  realised: how much of the local layer's command the robot executes,
  sum_t |v_measured(t)|_1 / sum_t |v_commanded(t)|_1 over a trial (the fuzzy layer
  projects a command onto one mode and holds the wheels while they re-steer; NaN for
  ``pure``, whose commands are wheel commands).
- struck: collisions that were the other body's doing: the robot at rest or moving away
  along the contact normal while a worker, a cart or another robot closed on it
  (:func:`services.sim.movers.struck`). A success has no collision of either kind.
- movers: ``reactive`` (default: workers keep their distance and walk around, carts stop
  for the robot) or ``blind`` (they follow their loops whatever stands there), per
  scenario file or for a whole evaluation (:mod:`services.sim.movers`).
"""

from __future__ import annotations

import json
import math
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from services.common import atomic, fanout
from services.common.fanout import Executor
from services.common.kinematics import MODE_NAMES
from services.common.robot import ConfigError, RobotConfig, default_robot
from services.fuzzy.controller import ControllerSettings
from services.planner.astar import GlobalPlanner
from services.planner.dock import DockSettings
from services.planner.follower import LOOKAHEAD, WaypointFollower
from services.planner.local import LocalContext, LocalPlanner, SectorView, make_local_planner
from services.planner.shield import make_shield, shield_wanted
from services.policy import DEFAULT_POLICY
from services.rollout import Recorder, Rollout
from services.sim.fast import FastSingle
from services.sim.lidar import LidarConfig
from services.sim.scenario import SHIPPED, Scenario, base_name, load_scenario
from services.task.observation import ROUTE_BASE_TIME, ROUTE_TIME_PER_M, TaskConfig, policy_state

METHODS = ("proposed", "pure", "dwa", "teb")
PAPER = {  # Wang et al., Table (PP m, AS m/s, PE %, SR %)
    ("S1", "dwa"): (0.184, 0.358, 98.7, 90.0), ("S1", "teb"): (0.097, 0.437, 92.4, 73.3),
    ("S1", "proposed"): (0.199, 0.506, 74.8, 96.7), ("S2", "dwa"): (0.185, 0.384, 99.5, 84.8),
    ("S2", "teb"): (0.068, 0.478, 97.4, 87.9), ("S2", "proposed"): (0.155, 0.616, 90.6, 100.0),
    ("S3", "dwa"): (0.187, 0.424, 102.2, 66.7), ("S3", "teb"): (0.116, 0.489, 99.0, 85.2),
    ("S3", "proposed"): (0.161, 0.558, 86.1, 92.6),
}


@dataclass
class EvalConfig:
    backend: str = "pybullet"  # pybullet | fast
    lookahead: float = LOOKAHEAD  # [m] local goal distance along the A* path (the policies' route carrot)
    base_time: float = ROUTE_BASE_TIME  # [s] time limit T = base_time + time_per_m * L* (route_time_limit)
    time_per_m: float = ROUTE_TIME_PER_M  # [s/m]
    goal_tol: float = 0.2  # [m] arrived within this distance of the goal
    dock_time: float = 3.0  # [s] after arriving, the final approach (services/planner/dock.py) for at most this long
    dock: DockSettings = field(default_factory=DockSettings)  # ... to within dock.tol, then braking to rest (PP there)
    stop_time: float = 2.0  # [s] longest braking (zero command through the fuzzy controller's ramps)
    rest_speed: float = 0.01  # [m/s, rad/s] at rest below this on every body axis
    policy: str = str(DEFAULT_POLICY)  # proposed policy directory
    pure_policy: str = str(Path(__file__).parent / "policy" / "trained_pure")
    shield: bool | str = False  # proposed: a SafetyShield before the fuzzy controller (True/"on", "dwa"; not the method's)
    min_dwell: float | None = None  # [s] minimum time in a mode (None: the policy's own, else the default)
    clearance_weight: float | None = None  # A*'s cost near obstacles (None: GlobalPlanner's default; 0: shortest)
    dwa_margin: float | None = None  # [m] DWA's safety margin (None: dwa.yaml's); also DAgger's DWA expert
    movers: bool | None = None  # DWA, TEB and the shield predict moving clusters (None: their yaml's); DAgger: False
    dwa_view: str = "points"  # DWA sees the LiDAR points, or only the policy's 36 sectors ("sectors", SectorView)
    driver: str = "policy"  # proposed: the policy, or a driver registered in its place (register_driver)

    def label(self, method: str) -> str:
        """The method's name in tables and JSON (``proposed+shield``, ``proposed+shield-dwa``)."""
        if method != "proposed":
            return method
        name = method if self.driver == "policy" else f"proposed[{self.driver}]"
        site = policy_site(self.policy)
        if site:  # a site-trained policy is its own row, never the generic one's
            name += f"-site-{Path(site).stem}"
        if not shield_wanted(self.shield):
            return name
        return name + ("+shield-dwa" if self.shield == "dwa" else "+shield")


def policy_site(policy: str | Path) -> str:
    """The deployment map a policy was site-trained on (its policy.json's ``site``), or ""."""
    meta = Path(policy) / "policy.json"
    try:
        return str(json.loads(meta.read_text()).get("site") or "")
    except (OSError, ValueError, AttributeError):
        return ""


@dataclass
class Trial:
    scenario: str
    task: int
    method: str
    success: bool
    collision: str | None
    timeout: bool
    final_error: float  # [m]
    time: float  # [s]
    travelled: float  # [m]
    planned: float  # [m]
    drag: float  # [m/s] mean per step
    jerk: float  # [m/s^3] mean
    modes: dict[str, float] = field(default_factory=dict)
    trajectory: list[list[float]] = field(default_factory=list)  # [x, y, mode index]
    realised: float = float("nan")  # share of the commanded |twist| the robot executed
    struck: bool = False  # the collision was the other body's doing (services.sim.movers.struck)
    overshoot: bool = False  # arrived, but came to rest outside the goal tolerance


class PolicyPlanner:
    """The SAC policy behind the local planner interface (uses ``ctx.obs``).

    ``policy``: a policy directory, or a loaded :class:`~services.policy.networks.Policy`.
    With a :class:`~services.planner.shield.SafetyShield` (``--shield``) a command that
    would bring the footprint within its margin of a LiDAR point is replaced by the
    nearest one that does not (the policy's actions are in [-1, 1] of the limits; the
    shield works in m/s and rad/s).
    """

    def __init__(self, policy, shield=None):
        if isinstance(policy, (str, Path)):
            from services.policy.networks import Policy  # torch loads only when a learned policy drives

            policy = Policy.load(policy)
        self.policy = policy
        self.state = policy_state(self.policy.meta)  # the state this policy was trained on
        self.shield = shield

    def reset(self) -> None:
        if self.shield is not None:
            self.shield.reset()

    def act(self, ctx: LocalContext) -> np.ndarray:
        action = self.policy.act(ctx.obs)
        if self.shield is None:
            return action
        limits = self.shield.robot.limits
        return self.shield.filter(ctx, action * limits) / limits


def proposed_planner(cfg: EvalConfig, robot: RobotConfig, policy=None) -> PolicyPlanner:
    """The proposed method's local layer: ``policy`` (default: ``cfg.policy``) through ``cfg.shield``."""
    kw = {} if cfg.movers is None else {"predict_movers": cfg.movers}
    return PolicyPlanner(cfg.policy if policy is None else policy, make_shield(robot, cfg.shield, **kw))


# ---- drivers of the proposed method's slot ---------------------------------------------
# "policy" is the method. Other code (the experiments) registers a driver under a name to
# run something else in its place through the same loop and metrics, selected with
# EvalConfig.driver (`eval --driver` where one is registered); the label says which.
DriverFactory = Callable[[EvalConfig, RobotConfig], LocalPlanner]
_DRIVERS: dict[str, DriverFactory] = {}


def register_driver(name: str, factory: DriverFactory) -> None:
    """Make ``EvalConfig(driver=name)`` drive ``factory(cfg, robot)`` in the proposed method's place."""
    if name == "policy":
        raise ValueError("'policy' is the method's own driver")
    _DRIVERS[name] = factory


def driver_names() -> list[str]:
    """The method's own driver, "policy", and every registered one."""
    return ["policy", *sorted(_DRIVERS)]


def make_method(method: str, robot: RobotConfig, cfg: EvalConfig):
    if method == "proposed":
        if cfg.driver == "policy":
            return proposed_planner(cfg, robot), "hierarchical"
        if cfg.driver not in _DRIVERS:
            raise ValueError(f"unknown driver {cfg.driver!r} (known: {', '.join(driver_names())})")
        return _DRIVERS[cfg.driver](cfg, robot), "hierarchical"
    if method == "pure":
        return PolicyPlanner(cfg.pure_policy), "pure"
    if method == "dwa":
        if cfg.dwa_view not in ("points", "sectors"):
            raise ValueError(f"dwa_view must be 'points' or 'sectors', got {cfg.dwa_view!r}")
        kw = {} if cfg.dwa_margin is None else {"safety_margin": cfg.dwa_margin}
        if cfg.dwa_view == "sectors":
            kw["predict_movers"] = False  # a single state has no motion to track
        elif cfg.movers is not None:
            kw["predict_movers"] = cfg.movers
        dwa = make_local_planner("dwa", robot, **kw)
        return (SectorView(dwa, robot) if cfg.dwa_view == "sectors" else dwa), "hierarchical"
    if method == "teb":
        return make_local_planner(method, robot, **({} if cfg.movers is None else {"predict_movers": cfg.movers})), \
            "hierarchical"
    raise ValueError(f"unknown method {method!r} (known: {', '.join(METHODS)})")


def controller_for(local, cfg: EvalConfig) -> ControllerSettings:
    """The fuzzy controller a trial drives through: ``cfg.min_dwell`` if set, else the
    dwell a policy's policy.json says it was trained with, else the default."""
    dwell = cfg.min_dwell
    if dwell is None and isinstance(local, PolicyPlanner):
        dwell = local.policy.meta.get("min_dwell")
    return ControllerSettings.with_dwell(dwell)


def _make_world(backend: str, robot: RobotConfig, scn: Scenario, lidar: LidarConfig, seed: int):
    if backend == "fast":
        return FastSingle(robot, scn, lidar, seed=seed)
    if backend == "pybullet":
        from services.sim.world import PybulletWorld  # pybullet loads only for a pybullet trial

        return PybulletWorld(robot, scn, lidar, seed=seed)
    raise ValueError(f"backend must be 'pybullet' or 'fast', got {backend!r}")


def run_trial(scn: Scenario, task_index: int, method: str, cfg: EvalConfig = EvalConfig(), seed: int = 0,
              robot: RobotConfig | None = None, planner_cache: dict | None = None,
              recorder: Recorder | None = None, state: TaskConfig | None = None) -> Trial:
    """Drive one task end to end (a :class:`~services.rollout.Rollout`) and measure it.

    ``recorder(obs, action, ctx)`` sees every navigation step (data collection);
    ``state`` sets which policy state is built (default: the one the local method needs).
    """
    robot = robot or default_robot()
    lidar = LidarConfig()
    task = scn.tasks[task_index]
    cache = planner_cache if planner_cache is not None else {}
    gp = cache.get((scn.name, cfg.clearance_weight))
    if gp is None:
        kw = {} if cfg.clearance_weight is None else {"clearance_weight": cfg.clearance_weight}
        gp = cache[(scn.name, cfg.clearance_weight)] = GlobalPlanner(scn, robot, **kw)
    path = gp.plan(task.start[:2], task.goal)
    follower = WaypointFollower(path, lookahead=cfg.lookahead)
    local, action_mode = make_method(method, robot, cfg)
    local.reset()
    limit = cfg.base_time + cfg.time_per_m * path.reference_length
    with _make_world(cfg.backend, robot, scn, lidar, seed) as world:
        run = Rollout(world, robot, lidar, scn, task, follower, local, action_mode,
                      state or getattr(local, "state", TaskConfig()), controller_for(local, cfg),
                      over_limits=isinstance(local, PolicyPlanner), dock=cfg.dock, recorder=recorder)
        arrived = run.navigate(limit, cfg.goal_tol)
        t_arrival, travelled_arrival = run.time, run.travelled
        if arrived:  # the final approach onto the goal, then brake to rest
            run.dock(cfg.dock_time)
            run.brake(cfg.stop_time, cfg.rest_speed)
        err = run.error()
    collision, steps = run.collision, max(run.steps, 1)
    return Trial(scn.name, task_index, method, bool(arrived and collision is None and err <= cfg.goal_tol), collision,
                 bool(not arrived and collision is None), float(err), float(t_arrival), float(travelled_arrival),
                 float(path.reference_length), run.drag_sum / steps, run.jerk_sum / steps, run.mode_shares(),
                 run.trajectory, realised=run.executed / run.commanded if run.commanded > 0 else float("nan"),
                 struck=run.struck, overshoot=bool(arrived and collision is None and err > cfg.goal_tol))


def aggregate(trials: list[Trial], method: str) -> dict:
    ok = [t for t in trials if t.success]
    n = len(trials)
    modes = {m: float(np.mean([t.modes.get(m, 0.0) for t in trials])) if trials else 0.0 for m in MODE_NAMES}
    nan = float("nan")
    return {
        "method": method,
        "PP": float(np.mean([t.final_error for t in ok])) if ok else nan,
        "AS": float(np.mean([t.travelled / max(t.time, 1e-9) for t in ok])) if ok else nan,
        "PE": float(100 * np.mean([t.planned / max(t.travelled, 1e-9) for t in ok])) if ok else nan,
        "SR": float(100 * len(ok) / n) if n else nan,
        "successes": len(ok),
        "trials": n,
        "drag": float(np.mean([t.drag for t in trials])) if trials else nan,
        "jerk": float(np.mean([t.jerk for t in trials])) if trials else nan,
        "realised": float(np.mean(real)) if (real := [t.realised for t in trials if np.isfinite(t.realised)]) else nan,
        "modes": modes,
        "collisions": sum(t.collision is not None for t in trials),
        "timeouts": sum(t.timeout for t in trials),
        "struck": sum(t.struck for t in trials),
        "overshoots": sum(t.overshoot for t in trials),
    }


def trial_job(job: tuple) -> Trial:
    """One shard of :func:`trial_jobs`, run where the executor put it (a pool process, a Ray
    worker); the A* planners it builds stay cached in that process for its next shards."""
    scn_ref, task, method, cfg, seed = job
    scn = load_scenario(scn_ref) if isinstance(scn_ref, str) else scn_ref
    cache = trial_job.cache if hasattr(trial_job, "cache") else {}
    trial_job.cache = cache
    return run_trial(scn, task, method, cfg, seed, planner_cache=cache)


def trial_jobs(method: str, scenarios: list[str], trials: int | None = None, seed: int = 0,
               cfg: EvalConfig = EvalConfig()) -> list[tuple]:
    """The evaluation's shards, one per scenario x task (of ``method``): what :func:`trial_job`
    takes, task k of a scenario driven with seed ``seed + k``."""
    jobs = []
    for name in scenarios:
        scn = load_scenario(name)
        if trials is not None and trials > len(scn.tasks):  # refused, not cut down to what is there
            raise ConfigError(f"{trials} trials asked of {scn.name}, which has {len(scn.tasks)} tasks")
        n = len(scn.tasks) if trials is None else trials
        jobs += [(name, k, method, cfg, seed + k) for k in range(n)]
    return jobs


def evaluate(method: str, scenarios: list[str], trials: int | None = None, seed: int = 0,
             cfg: EvalConfig = EvalConfig(), workers: int = 2, progress: bool = True,
             executor: Executor | None = None) -> tuple[dict, list[Trial]]:
    """Run ``trials`` tasks (all by default) of each scenario; returns (results, trials).

    The trials run on ``executor`` (:mod:`services.common.fanout`: e.g. Ray's, ``eval
    --ray``), by default on a pool of ``workers`` processes here. Whichever runs them,
    the jobs, their seeds and the order the trials come back in are the same, and so are
    the results, bit for bit.
    """
    jobs = trial_jobs(method, scenarios, trials, seed, cfg)
    done: list[Trial] = []
    bar = tqdm(total=len(jobs), desc=f"eval {cfg.label(method)}", disable=not progress, dynamic_ncols=True)
    with nullcontext(executor) if executor is not None else fanout.local(workers, len(jobs)) as ex:
        for tr in ex.map(trial_job, jobs):
            done.append(tr)
            bar.update(1)
            bar.set_postfix(sr=f"{np.mean([t.success for t in done]):.2f}")
    bar.close()
    results = {}
    for name in scenarios:
        key = Path(name).stem if name not in SHIPPED else name
        results[key] = aggregate([t for t in done if t.scenario == load_scenario(name).name], cfg.label(method))
    return results, done


def format_table(results: dict[str, dict]) -> str:
    rows = ["| Env | Method | PP (m) | AS (m/s) | PE (%) | SR (%) | failures: hit / struck / timeout | drag (m/s) | "
            "jerk (m/s^3) | realised (%) | SM/OM/LM/RM (%) |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for env, r in results.items():
        modes = "/".join(f"{100 * r['modes'][m]:.0f}" for m in MODE_NAMES)
        over = f" + {r['overshoots']} overshot" if r.get("overshoots") else ""  # rested outside the tolerance
        rows.append(f"| {env} | {r['method']} | {r['PP']:.3f} | {r['AS']:.3f} | {r['PE']:.1f} | "
                    f"{r['SR']:.1f} ({r['successes']}/{r['trials']}) | {_hit_struck(r)} / {r['timeouts']}{over} | "
                    f"{r['drag']:.4f} | {r['jerk']:.2f} | {100 * r['realised']:.0f} | {modes} |")
    return "\n".join(rows)


def _hit_struck(r: dict) -> str:
    """``hit / struck``: collisions that were the robot's doing, and the other body's."""
    return f"{r['collisions'] - r.get('struck', 0)} / {r.get('struck', 0)}"


def compare_table(all_results: dict[str, dict[str, dict]]) -> str:
    """Markdown table like the method's, with the paper's figures beside ours; ``S3:blind``
    rows are S3 with movers that follow their loops blind (the paper has no such row)."""
    rows = ["| Env | Method | PP (m) ours / paper | AS (m/s) ours / paper | PE (%) ours / paper | SR (%) ours / paper "
            "| collisions: hit / struck |",
            "|---|---|---|---|---|---|---|"]
    envs = list(dict.fromkeys(e for res in all_results.values() for e in res))
    for env in sorted(envs, key=lambda e: (SHIPPED.index(base_name(e)) if base_name(e) in SHIPPED else 99, e)):
        for method in METHODS:
            r = all_results.get(method, {}).get(env)
            if r is None:
                continue
            p = PAPER.get((env, method))
            ps = [f"{v:.3f}" if i < 2 else f"{v:.1f}" for i, v in enumerate(p)] if p else ["-"] * 4
            rows.append(f"| {env} | {method} | {r['PP']:.3f} / {ps[0]} | {r['AS']:.3f} / {ps[1]} | "
                        f"{r['PE']:.1f} / {ps[2]} | {r['SR']:.1f} ({r['successes']}/{r['trials']}) / {ps[3]} | "
                        f"{_hit_struck(r)} |")
    return "\n".join(rows)


def plot_trials(trials: list[Trial], out_dir: Path, all_results: dict[str, dict[str, dict]] | None = None) -> None:
    """Trajectories over each scenario map coloured by mode, and a bar chart of the methods."""
    import matplotlib  # only for plots (--plots): the evaluation itself never loads it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon

    out_dir.mkdir(parents=True, exist_ok=True)
    colours = {0: "tab:blue", 1: "tab:green", 2: "tab:orange", 3: "tab:red", -1: "tab:grey"}
    for (scn_name, method) in sorted({(t.scenario, t.method) for t in trials}):
        scn = load_scenario(scn_name) if base_name(scn_name) in SHIPPED else None
        fig, ax = plt.subplots(figsize=(9, 6.5))
        if scn is not None:
            for b in scn.boxes():
                ax.add_patch(Polygon(b.corners(), color="0.35"))
            for c in scn.cylinders():
                ax.add_patch(Circle(c.center, c.radius, color="0.35"))
        for t in (t for t in trials if t.scenario == scn_name and t.method == method):
            tr = np.asarray(t.trajectory)
            for m, col in colours.items():
                sel = tr[:, 2] == m
                ax.scatter(tr[sel, 0], tr[sel, 1], s=1.5, color=col)
            ax.plot(tr[-1, 0], tr[-1, 1], "o" if t.success else "x", color="k", ms=4)
        for m, col in colours.items():
            if m >= 0:
                ax.scatter([], [], color=col, label=MODE_NAMES[m])
        ax.legend(loc="upper right", markerscale=3)
        ax.set_aspect("equal")
        ax.set_title(f"{scn_name} - {method}: trajectories coloured by motion mode (x = failure)")
        fig.tight_layout()
        with atomic.atomic_path(out_dir / f"traj_{scn_name.replace(':', '-')}_{method}.png") as tmp:
            fig.savefig(tmp, dpi=100)
        plt.close(fig)
    if all_results:
        fig, axes = plt.subplots(1, 4, figsize=(16, 4))
        envs = list(dict.fromkeys(e for res in all_results.values() for e in res))
        for ax, key in zip(axes, ("SR", "AS", "PE", "PP")):
            w = 0.8 / max(len(all_results), 1)
            for k, (method, res) in enumerate(all_results.items()):
                ax.bar(np.arange(len(envs)) + k * w, [res.get(e, {}).get(key, np.nan) for e in envs], w, label=method)
            ax.set_xticks(np.arange(len(envs)) + 0.4 - w / 2, envs)
            ax.set_title(key)
        axes[0].legend()
        fig.tight_layout()
        with atomic.atomic_path(out_dir / "compare.png") as tmp:
            fig.savefig(tmp, dpi=100)
        plt.close(fig)


def _finite(x):
    """NaN (a metric with no successful trial) -> null, so the file is strict JSON."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def save_json(results: dict, path: str | Path) -> None:
    atomic.write_text(path, json.dumps(_finite(results), indent=2, allow_nan=False))


def trials_json(trials: list[Trial]) -> list[dict]:
    return [{k: v for k, v in asdict(t).items() if k != "trajectory"} for t in trials]


def elapsed(t0: float) -> str:
    return f"{time.perf_counter() - t0:.0f} s"
