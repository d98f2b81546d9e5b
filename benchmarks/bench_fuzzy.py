"""Fuzzy controller latency: ours (one command, batch of 4096) vs scikit-fuzzy.

The peer is the same rule base (flattened to its equivalent 24 single-level rules,
see ``services.fuzzy.rules.flattened_rules``) in scikit-fuzzy's ControlSystem with
mean-of-maximum defuzzification, fed the same commands. The method reports 4.59 ms
per step on its robot.
"""

from __future__ import annotations

import math

import numpy as np

from benchmarks.common import table, time_calls
from services.common.robot import default_robot
from services.fuzzy.controller import ModeSelector, target_wheels, target_wheels_batch
from services.fuzzy.membership import fuzzy_inputs
from services.fuzzy.rules import flattened_rules

PAPER_MS = 4.59


def commands(n: int, seed: int = 0) -> np.ndarray:
    """Random commands within the robot's limits."""
    robot = default_robot()
    return np.random.default_rng(seed).uniform(-1, 1, (n, 3)) * robot.limits


def skfuzzy_system(selector: ModeSelector):
    """The same rule base as a scikit-fuzzy ControlSystemSimulation (peer)."""
    import skfuzzy as fuzz
    from skfuzzy import control as ctrl

    sets = selector.sets
    r_cap = 3 * sets.R["RI"].b
    e_cap = 3 * sets.E["TL"].b
    uni = {
        "R": np.linspace(0, r_cap, 601),
        "A": np.linspace(0, math.pi / 2, 601),
        "E": np.linspace(0, e_cap, 601),
    }
    ants = {k: ctrl.Antecedent(u, k) for k, u in uni.items()}
    for key, group in (("R", sets.R), ("A", sets.A), ("E", sets.E)):
        lo, hi = uni[key][0], uni[key][-1]
        for name, mf in group.items():
            pts = [min(max(p, lo - 1e-6), hi + 1e-6) for p in (mf.a, mf.b, mf.c, mf.d)]
            ants[key][name] = fuzz.trapmf(uni[key], pts)
    mode = ctrl.Consequent(np.linspace(-0.5, 3.5, 401), "mode", defuzzify_method="mom")
    for i, name in enumerate(("SM", "OM", "LM", "RM")):
        mode[name] = fuzz.trimf(mode.universe, [i - 0.5, i, i + 0.5])
    rules = [
        ctrl.Rule(ants["R"][r] & ants["A"][a] & ants["E"][e], mode[m.name])
        for r, a, e, m in flattened_rules()
    ]
    sim = ctrl.ControlSystemSimulation(ctrl.ControlSystem(rules))
    return sim, r_cap, e_cap


def skfuzzy_mode(sim, r_cap: float, e_cap: float, cmd) -> int:
    r, a, e = fuzzy_inputs(*cmd)
    sim.input["R"] = min(r, r_cap)
    sim.input["A"] = a
    sim.input["E"] = min(e, e_cap)
    sim.compute()
    return int(round(sim.output["mode"]))


def measure(quick: bool = False) -> dict:
    robot = default_robot()
    selector = ModeSelector(robot)
    cmds = commands(2000)
    n_single = 2000 if quick else 20000
    it = iter(np.tile(cmds, (n_single // len(cmds) + 2, 1)).tolist())
    single = time_calls(lambda: target_wheels(selector, *next(it)), n_single)
    batch = commands(4096, seed=1)
    t_batch = time_calls(lambda: target_wheels_batch(selector, batch), 5 if quick else 30, warmup=3)
    sim, r_cap, e_cap = skfuzzy_system(selector)
    it2 = iter(np.tile(cmds, (2, 1)).tolist())
    sk = time_calls(lambda: skfuzzy_mode(sim, r_cap, e_cap, next(it2)), 50 if quick else 300, warmup=5)
    ours_us = float(np.median(single) * 1e6)
    sk_us = float(np.median(sk) * 1e6)
    return {
        "single_median_us": ours_us,
        "single_p99_us": float(np.percentile(single, 99) * 1e6),
        "batch4096_per_s": float(4096 / np.median(t_batch)),
        "skfuzzy_single_median_us": sk_us,
        "speedup_vs_skfuzzy": sk_us / ours_us,
        "speedup_vs_paper": PAPER_MS * 1e3 / ours_us,
    }


def render(f: dict) -> str:
    rows = [
        ("one command, median [us]", f"{f['single_median_us']:.1f}", f"{f['skfuzzy_single_median_us']:.1f} (scikit-fuzzy)",
         f"{f['speedup_vs_skfuzzy']:.0f}x"),
        ("one command, p99 [us]", f"{f['single_p99_us']:.1f}", "", ""),
        ("one command vs paper [us]", f"{f['single_median_us']:.1f}", f"{PAPER_MS * 1e3:.0f} (paper)",
         f"{f['speedup_vs_paper']:.0f}x"),
        ("batch of 4096 [commands/s]", f"{f['batch4096_per_s']:.0f}", "", ""),
    ]
    return table(rows, "swervenav bench fuzzy")
