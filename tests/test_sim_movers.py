"""Reactive workers and carts (services/sim/movers.py), blind ones as before, and collisions
that say who hit whom, in both backends."""

import math

import numpy as np
import pytest

from services.common.robot import ConfigError, default_robot
from services.sim import geometry as geo
from services.sim.fast import FastSingle, FastWorld
from services.sim.movers import MoverSettings, Movers, struck
from services.sim.scenario import Box, Dynamic, Scenario, load_scenario, parse_scenario
from services.sim.world import PybulletWorld

ROBOT = default_robot()
FOOT = (ROBOT.footprint_length / 2, ROBOT.footprint_width / 2)
STILL = (np.zeros(4), np.zeros(4))


def _hall(width: float, *dynamic: Dynamic, static=(), movers: str = "reactive") -> Scenario:
    return Scenario("hall", (0.0, 0.0, 14.0, width), list(static), list(dynamic)).with_movers(movers)


def _field(scn: Scenario) -> Movers:
    return Movers([scn.dynamic], [scn.movers], FOOT, scn.segments()[None], scn.circles()[None])


def _gap_to_robot(m: Movers, robot: np.ndarray, j: int = 0) -> float:
    gap, _ = geo.rect_point_gap(robot, *FOOT, m.pos[0, j])
    return float(gap - m.radius[0, j])


def _walk(scn: Scenario, robot=(7.0, 2.0, 0.0), steps: int = 300):
    """A worker's loop past a robot standing at ``robot``: (positions, least gap to the robot,
    least gap to any static shape)."""
    m = _field(scn)
    robot = np.asarray(robot, dtype=float)
    path, least, least_wall = [], math.inf, math.inf
    for _ in range(steps):
        m.step(0.1, robot[None, None])
        path.append(m.pos[0, 0].copy())
        least = min(least, _gap_to_robot(m, robot))
        g, _ = m._static_gap(m.pos[0, :1], m.radius[0, :1], np.zeros(1, dtype=int))
        least_wall = min(least_wall, float(g.min()))
    return np.array(path), least, least_wall


# ---- workers ------------------------------------------------------------------------------
def test_a_worker_walks_around_a_robot_at_rest_where_there_is_room():
    w = Dynamic("worker", ((1.0, 2.0), (13.0, 2.0)), 0.8, name="w")
    path, least, least_wall = _walk(_hall(5.0, w))
    assert path[:, 0].max() > 12.0  # it got past the robot (x = 5.8 ... 8.2) to its far waypoint
    assert least > 0.3  # never touched it, and kept well off (personal distance 0.6 m)
    assert least_wall > 0.0  # ... nor walked into a wall stepping aside


def test_a_worker_waits_where_there_is_no_room_to_pass():
    w = Dynamic("worker", ((1.0, 1.5), (13.0, 1.5)), 0.8, name="w")
    path, least, least_wall = _walk(_hall(3.0, w), robot=(7.0, 1.5, 0.0))  # 0.85 m each side of the robot
    assert path[:, 0].max() < 5.8  # never beyond the robot's rear face
    assert least > 0.1 and least_wall >= 0.0
    assert np.ptp(path[-50:], axis=0).max() < 0.3  # it stands (and sways), waiting


def test_a_worker_does_not_step_into_a_shelf_beside_its_way():
    shelf = Box((7.0, 3.3), (4.0, 0.6), name="shelf")
    w = Dynamic("worker", ((1.0, 2.0), (13.0, 2.0)), 0.8, name="w")
    _, least, least_wall = _walk(_hall(5.0, w, static=[shelf]), robot=(7.0, 1.2, 0.0))
    assert least > 0.1 and least_wall >= 0.0


def test_a_worker_keeps_its_loop_when_no_robot_is_near():
    w = Dynamic("worker", ((1.0, 2.0), (13.0, 2.0)), 0.8, name="w")
    path, _, _ = _walk(_hall(5.0, w), robot=(100.0, 100.0, 0.0), steps=200)
    assert np.abs(path[:, 1] - 2.0).max() < 0.05  # on its line, both ways
    assert path[:, 0].max() > 12.5 and path[-1, 0] < 10.0


# ---- carts --------------------------------------------------------------------------------
def test_a_cart_stops_inside_its_stop_field_and_goes_on_once_clear():
    cart = Dynamic("cart", ((1.0, 2.0), (13.0, 2.0)), 0.5, size=(1.2, 0.8), name="c")
    m = _field(_hall(5.0, cart))
    robot = np.array([[[8.0, 2.0, 0.0]]])
    states = []
    for _ in range(300):
        m.step(0.1, robot)
        states.append(m.cart_state[0, 0])
    assert 1 in states and states[-1] == 2  # warned, then stopped
    assert m.speed[0, 0] == 0.0
    stop, _ = m.fields()
    assert geo.rects_overlap(stop[0, 0], geo.robot_boxes(robot[0, 0], *FOOT))  # the robot is in the field
    body = np.array([*m.pos[0, 0], *m.half[0, 0], m.heading[0, 0]])
    assert not geo.rects_overlap(body, geo.robot_boxes(robot[0, 0], *FOOT))  # ... and untouched
    front = m.pos[0, 0, 0] + 0.6
    assert 0.2 < (8.0 - FOOT[0]) - front < 1.5  # it stopped short, by about its margin
    x = m.pos[0, 0, 0]
    for _ in range(40):
        m.step(0.1, np.array([[[8.0, 10.0, 0.0]]]))  # the robot drives off
    assert m.pos[0, 0, 0] > x + 0.5 and m.cart_state[0, 0] == 0


def test_a_cart_slows_to_creep_in_its_warning_field():
    cart = Dynamic("cart", ((1.0, 2.0), (13.0, 2.0)), 0.5, size=(1.2, 0.8), name="c")
    m = _field(_hall(5.0, cart))
    robot = np.array([[[8.0, 2.0 + 0.55 + FOOT[1] - 0.05, 0.0]]])  # its edge 5 cm inside the fields' width
    m.s[0, 0] = 3.3  # the cart's front 1.9 m short of the robot's rear: warning field, not stop field
    m.step(0.1, robot)  # (its fields follow its pose from the next step on)
    for _ in range(20):
        m.step(0.1, robot)
        assert m.cart_state[0, 0] == 1
    assert m.speed[0, 0] == pytest.approx(0.3 * 0.5)  # creeping at v_c = 0.3 v0


# ---- blind movers are what they were ------------------------------------------------------
def test_blind_movers_are_on_their_loops_step_for_step_in_both_backends():
    scn = load_scenario("S3:blind")
    assert scn.name == "S3:blind" and scn.movers.mode == "blind"
    fast = FastSingle(ROBOT, scn)
    fast.reset(scn.tasks[0].start)
    with PybulletWorld(ROBOT, scn) as pb:
        pb.reset(scn.tasks[0].start)
        for k in range(1, 40):
            fast.step(*STILL)
            pb.step(*STILL)
            for world in (fast, pb):
                for (name, x, y, h), d in zip(world.dynamic_poses(), scn.dynamic):
                    assert (name, x, y, h) == (d.name, *d.pose_at(world.time)), (name, k)


def test_reactive_movers_start_on_their_loops_and_differ_only_near_the_robot():
    scn = load_scenario("S3")
    assert scn.movers.mode == "reactive"
    blind = FastWorld(ROBOT, [scn.with_movers("blind")])
    live = FastWorld(ROBOT, [scn])
    far = np.array([[100.0, 100.0, 0.0]])
    for w in (blind, live):
        w.reset([0], far)
    for _ in range(100):
        for w in (blind, live):
            w.step(np.zeros((1, 4)), np.zeros((1, 4)))
    for (_, *b), (_, *r), d in zip(blind.dynamic_poses(0), live.dynamic_poses(0), scn.dynamic):
        assert math.dist(b[:2], r[:2]) < (0.05 if d.type == "cart" else 0.5), d.name  # workers skirt walls


def test_seeded_reactive_runs_repeat_exactly():
    scn = load_scenario("S3")

    def run():
        w = FastWorld(ROBOT, [scn] * 3, seed=5)
        w.reset([0, 1, 2], np.array([t.start for t in scn.tasks[:3]]))
        rng = np.random.default_rng(0)
        for _ in range(150):
            w.step(rng.uniform(-0.5, 0.5, (3, 4)), rng.uniform(-0.6, 0.6, (3, 4)))
        return np.concatenate([w.movers.pos.ravel(), w.movers.vel.ravel(), w.pose.ravel()])

    assert np.array_equal(run(), run())


def test_a_new_scenario_in_one_world_does_not_restart_the_others_movers():
    scn = load_scenario("S3")
    w = FastWorld(ROBOT, [scn, scn])
    w.reset([0, 1], np.array([[100.0, 100.0, 0.0]] * 2))
    for _ in range(30):
        w.step(np.zeros((2, 4)), np.zeros((2, 4)))
    before = w.movers.pos[0].copy()
    w.set_scenario(1, load_scenario("S1"))
    assert np.array_equal(w.movers.pos[0, : len(scn.dynamic)], before[: len(scn.dynamic)])


# ---- both backends agree ------------------------------------------------------------------
def test_the_backends_agree_on_reactive_movers_paths():
    """A robot at rest in a worker's way and a cart's: both backends' movers go the same way."""
    w = Dynamic("worker", ((1.0, 2.0), (13.0, 2.0)), 0.8, name="w")
    c = Dynamic("cart", ((1.0, 6.0), (13.0, 6.0)), 0.5, size=(1.2, 0.8), name="c")
    scn = Scenario("hall", (0.0, 0.0, 14.0, 8.0), [], [w, c])
    start = (7.0, 4.0, 0.0)
    fast = FastSingle(ROBOT, scn)
    fast.reset(start)
    with PybulletWorld(ROBOT, scn) as pb:
        pb.reset(start)
        worst = 0.0
        for _ in range(120):
            fast.step(*STILL)
            pb.step(*STILL)
            for (_, *a), (_, *b) in zip(fast.dynamic_poses(), pb.dynamic_poses()):
                worst = max(worst, math.dist(a[:2], b[:2]))
    assert worst < 0.05


# ---- who hit whom -------------------------------------------------------------------------
def test_struck_by_hand():
    at_rest = (0.0, 0.0, 0.0)
    # a worker 0.5 m to the left of a robot at rest, walking at it
    worker = np.array([0.0, FOOT[1] + 0.25, 0.3])
    assert struck(np.zeros(3), at_rest, FOOT, "circle", worker, (0.0, -0.6))
    # the robot drives into a worker standing still: its own doing
    assert not struck(np.zeros(3), (0.0, 0.5, 0.0), FOOT, "circle", worker, (0.0, 0.0))
    # both close in: the robot moved into it
    assert not struck(np.zeros(3), (0.0, 0.3, 0.0), FOOT, "circle", worker, (0.0, -0.6))
    # the robot backs away from a cart that catches it up: struck
    cart = np.array([FOOT[0] + 0.55, 0.0, 0.6, 0.4, 0.0])
    assert struck(np.zeros(3), (-0.2, 0.0, 0.0), FOOT, "box", cart, (-0.5, 0.0))
    # turning in place, its corner sweeps into a worker at rest: its own doing
    corner = np.array([FOOT[0] + 0.2, FOOT[1] + 0.2, 0.3])
    assert not struck(np.zeros(3), (0.0, 0.0, 0.8), FOOT, "circle", corner, (0.0, 0.0))


@pytest.mark.parametrize("backend", ["fast", "pybullet"])
def test_collisions_are_attributed_both_ways(backend):
    """A blind worker walks into a robot at rest (struck); the robot drives into a blind
    worker crossing slowly ahead of it (its own doing)."""
    make = (lambda s: FastSingle(ROBOT, s)) if backend == "fast" else (lambda s: PybulletWorld(ROBOT, s))
    walker = Dynamic("worker", ((1.0, 2.0), (13.0, 2.0)), 0.8, name="walker")
    world = make(_hall(5.0, walker, movers="blind"))
    world.reset((5.0, 2.0, 0.0))
    hit = next(s for s in (world.step(*STILL) for _ in range(60)) if s.collision)
    assert hit.collision == "walker" and hit.struck
    world.close()
    crosser = Dynamic("worker", ((9.0, 1.6), (9.0, 4.5)), 0.05, name="crosser")
    world = make(_hall(5.0, crosser, movers="blind"))
    world.reset((5.0, 2.0, 0.0))
    steer, speed = np.zeros(4), np.full(4, 0.6)
    hit = next(s for s in (world.step(steer, speed) for _ in range(100)) if s.collision)
    assert hit.collision == "crosser" and not hit.struck
    world.close()


def test_a_static_obstacle_is_never_struck():
    shelf = Box((9.0, 2.0), (1.0, 1.0), name="shelf")
    world = FastSingle(ROBOT, _hall(5.0, static=[shelf]))
    world.reset((5.0, 2.0, 0.0))
    hit = next(s for s in (world.step(np.zeros(4), np.full(4, 0.6)) for _ in range(100)) if s.collision)
    assert hit.collision == "shelf" and not hit.struck


# ---- the scenario file --------------------------------------------------------------------
def test_movers_in_a_scenario_file(tmp_path):
    base = {"bounds": [0, 0, 10, 10], "dynamic": [{"type": "worker", "waypoints": [[1, 1], [5, 1]], "speed": 0.5}]}
    assert parse_scenario(base).movers == MoverSettings()
    assert parse_scenario({**base, "movers": "blind"}).movers.mode == "blind"
    tuned = parse_scenario({**base, "movers": {"worker": {"personal": 0.9}, "cart": {"brake": 1.2}}})
    assert tuned.movers.worker.personal == 0.9 and tuned.movers.cart.brake == 1.2
    tuned.save(tmp_path / "tuned.yaml")
    assert load_scenario(tmp_path / "tuned.yaml").movers == tuned.movers  # round trip
    assert load_scenario(f"{tmp_path / 'tuned.yaml'}:blind").movers.worker.personal == 0.9
    for bad, says in (("sleepy", "reactive, blind"), ({"worker": {"persnal": 1}}, "persnal"),
                      ({"cart": {"brake": -1}}, "brake"), ({"cart": {"brake": 0}}, "brake"), (3, "mapping")):
        with pytest.raises(ConfigError, match=says):
            parse_scenario({**base, "movers": bad})


def test_the_vector_env_gives_the_critic_the_movers_motion():
    from services.task.vector import FastVecNav

    scn = load_scenario("S3")
    env = FastVecNav(2, pool=[scn], seed=0)
    env.reset()
    env.world.reset([0, 1], np.array([[10.0, 6.0, 0.0], [10.0, 6.0, math.pi / 2]]))
    m = env.movers()
    assert m.shape == (2, 4, 5) and (m[..., 4] == 1).all()  # S3 has 4 movers
    nearest = np.argmin(np.hypot(*(env.world.movers.pos[0] - [10.0, 6.0]).T))
    rel = env.world.movers.pos[0, nearest] - [10.0, 6.0]
    assert m[0, 0, :2] == pytest.approx(rel)  # heading 0: body frame = world frame
    assert m[1, 0, :2] == pytest.approx([rel[1], -rel[0]])  # turned 90 deg left
    assert m[0, 0, 2:4] == pytest.approx(env.world.movers.vel[0, nearest])  # the robot at rest
    _, _, _, _, info = env.step(np.zeros((2, 3), dtype=np.float32))
    assert info["movers"].shape == (2, 4, 5) and info["struck"].shape == (2,)


def test_the_evaluation_runs_blind_movers_as_rows_of_their_own():
    from services.eval_cli import with_movers
    from services.evaluate import compare_table

    assert with_movers(["S1", "S2", "S3"], None) == ["S1", "S2", "S3"]
    assert with_movers(["S1", "S2", "S3"], "both") == ["S1", "S2", "S3", "S3:blind"]  # S1, S2 have no movers
    assert with_movers(["S1", "S3"], "blind") == ["S1", "S3:blind"]
    row = {"PP": 0.05, "AS": 0.4, "PE": 95.0, "SR": 50.0, "successes": 1, "trials": 2, "collisions": 1, "struck": 1}
    table = compare_table({"dwa": {"S3:blind": row, "S3": row, "S1": row}})
    lines = [ln.split("|")[1].strip() for ln in table.splitlines()[2:]]
    assert lines == ["S1", "S3", "S3:blind"]  # in order, the blind row after its scenario
    assert table.splitlines()[-1].endswith("| 0 / 1 |") and "/ 66.7 |" not in table.splitlines()[-1]  # no paper row
