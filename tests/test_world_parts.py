"""worldsim's parts driven alone, synchronously, with plain numpy inputs (no bus)."""

import math

import numpy as np
import pytest

from zenform.config.faults import Fault
from zenform.law.kinematics import integrate_unicycle
from zenform.nodes.world.collisions import Collisions
from zenform.nodes.world.events import fault_edges, level
from zenform.nodes.world.latency import Latency
from zenform.nodes.world.physics import Physics
from zenform.nodes.world.slots import Slots
from zenform.nodes.world.status import Status, figures
from zenform.nodes.world.watchdog import Watchdog
from zenform.transport.wire import Command


def _cmd(robot: int, step: int, v: float, w: float, **kw) -> Command:
    return Command(robot=robot, step=step, t=step * 0.01, v=v, w=w, t_sense_wall=0.0, **kw)


# --- physics --------------------------------------------------------------------------


def test_physics_integrates_a_latched_command_like_the_reference_integrator():
    start = np.array([[0.0, 0.0, 0.3], [1.0, -2.0, -3.0], [5.0, 5.0, 1.0]])
    ph = Physics(start, dt=0.01)
    ph.latch(_cmd(0, 0, 0.5, 0.2), now=1.0)
    ph.latch(_cmd(1, 0, 1.0, 0.0), now=1.0)  # straight: the integrator's other branch
    ref = start.copy()
    for _ in range(50):  # held: the same command every step (zero-order hold)
        ph.integrate()
        ref = integrate_unicycle(ref, [0.5, 1.0, 0.0], [0.2, 0.0, 0.0], 0.01)
    assert np.array_equal(ph.pose, ref)  # bit for bit
    assert np.array_equal(ph.pose[2], start[2])  # never commanded: it stands still
    assert not np.array_equal(ph.pose[0], start[0])


def test_physics_keeps_the_newer_command_and_what_it_meant():
    ph = Physics(np.zeros((2, 3)), dt=0.01)
    assert ph.latch(_cmd(1, 7, 0.4, 0.1, ref_x=1.0, ref_y=2.0, ref_theta=0.5, frozen=True), 3.0)
    assert not ph.latch(_cmd(1, 6, 9.0, 9.0), 4.0)  # older than the held one: refused
    assert ph.cmd[1].tolist() == [0.4, 0.1] and ph.cmd_step[1] == 7 and ph.cmd_wall[1] == 3.0
    assert ph.desired[1].tolist() == [1.0, 2.0, 0.5] and ph.frozen[1]
    assert np.isnan(ph.desired[0]).all() and ph.cmd_step[0] == -1
    assert ph.latch(_cmd(1, 7, 0.2, 0.0), 5.0)  # the same step again is a correction
    ph.stop(np.array([False, True]))
    assert ph.cmd[1].tolist() == [0.0, 0.0]


def test_odometry_freezes_at_the_cut_and_resumes_after():
    ph = Physics(np.array([[0.0, 0.0, 0.0]]), dt=0.1)
    ph.latch(_cmd(0, 0, 1.0, 0.0), 0.0)
    ph.integrate()
    at_cut = ph.odometry(0, frozen_feed=True)
    ph.integrate()
    ph.integrate()
    assert ph.odometry(0, frozen_feed=True) == at_cut == pytest.approx((0.1, 0.0, 0.0))
    assert ph.odometry(0) == pytest.approx((0.3, 0.0, 0.0))
    ph.integrate()
    assert ph.odometry(0, frozen_feed=True) == pytest.approx((0.4, 0.0, 0.0))  # a new cut


# --- watchdog -------------------------------------------------------------------------


def test_lockstep_watchdog_stops_after_the_watchdog_time_in_steps_and_not_before():
    wd = Watchdog(2, timeout=0.05, dt=0.01, lockstep=True)
    cmd_step, wall = np.array([10, -1]), np.full(2, -math.inf)
    for k in range(10, 15):  # the command of step 10 is fresh for 5 steps
        stale, stopped = wd.check(k, now=1e9, cmd_step=cmd_step, cmd_wall=wall)
        assert stale.tolist() == [False, True] and stopped == [], k
    stale, stopped = wd.check(15, now=0.0, cmd_step=cmd_step, cmd_wall=wall)
    assert stale.tolist() == [True, True] and stopped == [0] and wd.stops == 1
    stale, stopped = wd.check(16, now=0.0, cmd_step=cmd_step, cmd_wall=wall)
    assert stale[0] and stopped == [] and wd.stops == 1  # one stop, not one per step
    cmd_step[0] = 16  # commands again, then go silent again: a second stop
    assert wd.check(17, 0.0, cmd_step, wall)[1] == []
    assert wd.check(21, 0.0, cmd_step, wall)[1] == [0] and wd.stops == 2


def test_realtime_watchdog_stops_after_the_watchdog_time_in_wall_seconds_and_not_before():
    # times exact in binary, so "at the watchdog time" is exactly that
    wd = Watchdog(2, timeout=0.25, dt=0.01, lockstep=False)
    cmd_step, wall = np.array([3, 3]), np.array([64.0, 64.5])
    # the step number plays no part in realtime
    stale, stopped = wd.check(10**6, now=64.25, cmd_step=cmd_step, cmd_wall=wall)
    assert not stale.any() and stopped == []
    stale, stopped = wd.check(0, now=64.3125, cmd_step=cmd_step, cmd_wall=wall)
    assert stale.tolist() == [True, False] and stopped == [0]
    stale, stopped = wd.check(0, now=64.8125, cmd_step=cmd_step, cmd_wall=wall)
    assert stale.tolist() == [True, True] and stopped == [1] and wd.stops == 2
    assert wd.steps == 25  # the lockstep equivalent of the same setting


# --- slots ----------------------------------------------------------------------------


def test_slot_claims_never_hand_one_slot_twice():
    slots = Slots({0, 1, 2}, hold=15.0)
    got = [slots.claim(f"t{i}", now=0.0) for i in range(3)]
    assert got == [0, 1, 2]
    assert slots.claim("t3", now=1.0) is None  # all reserved
    assert slots.claim("t1", now=1.0) == 1  # a retried claim gets its own slot again
    slots.set_alive(0, True)
    assert slots.claim("t4", now=20.0) == 1  # 1 and 2 lapsed, 0 is driven
    assert slots.claim("t5", now=20.0) == 2
    assert slots.claim("t6", now=20.0) is None


def test_a_dead_agents_slot_is_free_again():
    slots = Slots({3, 5}, hold=15.0)
    assert slots.claim("a", now=0.0) == 3
    assert slots.set_alive(3, True) is False
    assert slots.reserved == {}  # the claimant arrived: no reservation left
    assert slots.claim("b", now=1.0) == 5
    assert slots.claim("c", now=1.0) is None
    assert slots.set_alive(3, False) is True
    assert slots.alive == set() and slots.claim("c", now=2.0) == 3


# --- collisions -----------------------------------------------------------------------


def test_a_collision_is_counted_once_on_entry_not_every_step():
    c = Collisions(np.array([0.3, 0.5]), np.array([[10.0, 0.0]]), np.array([0.2]))
    far = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    assert c.check(far) == [] and c.count == 0 and c.min_distance == 3.0
    near = np.array([[0.0, 0.0, 0.0], [0.45, 0.0, 0.0]])  # inside the larger radius, 0.5
    (hit,) = c.check(near)
    assert (hit.robot, hit.other, c.count) == (0, "robot 1", 1)
    assert hit.distance == pytest.approx(0.45)
    for _ in range(5):
        assert c.check(near) == []  # still touching: the same collision
    assert c.count == 1 and c.min_distance == pytest.approx(0.45)
    c.check(far)
    assert len(c.check(near)) == 1 and c.count == 2  # parted, then touched again


def test_obstacle_contacts_use_the_obstacle_radius():
    c = Collisions(np.array([0.3]), np.array([[1.0, 0.0]]), np.array([0.2]))
    assert c.check(np.array([[0.79, 0.0, 0.0]])) == []  # 0.21 ≥ 0.2
    (hit,) = c.check(np.array([[0.81, 0.0, 1.0]]))
    assert hit.robot == 0 and hit.other == "obstacle 0" and c.count == 1


# --- status, events, latency ----------------------------------------------------------


def test_status_is_throttled_and_reports_unknowns_as_minus_one():
    s = Status(period=0.2)
    assert [s.due(t) for t in (0.0, 0.1, 0.2, 0.21, 0.3)] == [True, False, False, True, False]
    args = {
        "step": 50,
        "n_steps": 100,
        "dt": 0.02,
        "collisions": 2,
        "min_distance": math.inf,
        "leader": np.array([1.0, 1.0, 0.0]),
        "displacements": np.array([[0.0, 1.0], [1.0, 0.0]]),
        "pose": np.array([[1.0, 2.0, 0.0], [2.0, 4.0, 0.0]]),
        "alive": 2,
    }
    f = figures(**args)
    # targets (1, 2) and (2, 1): robot 1 is 3 m off, robot 0 on its target
    assert f["t"] == 1.0 and f["min_distance"] == -1.0 and f["max_error"] == 3.0
    assert f["collisions"] == 2 and f["alive"] == 2 and f["steps"] == 100
    unknown = figures(**{**args, "leader": np.full(3, np.nan), "min_distance": 0.5})
    assert unknown["max_error"] == -1.0 and unknown["min_distance"] == 0.5


def test_fault_edges_fall_on_their_steps():
    faults = (Fault(at=0.1, kind="partition", duration=0.2, robots=(0,)),)
    edges = {k: fault_edges(faults, k, 0.1) for k in range(5)}
    assert [k for k, e in edges.items() if e] == [1, 3]
    assert edges[1][0][:2] == (0.1, "fault") and edges[3][0][1] == "fault_end"
    assert level("collision") == "WARN" and level("run_started") == "INFO"


def test_latency_report_per_robot_and_missing_summaries():
    lat = Latency(2)
    for s in (0.001, 0.002, 0.003):
        lat.add(1, s, 0.0)
    rep = lat.report(
        {0: {"missed_deadlines": 4, "pose_age_ms_p99": 7.0, "dropped": 1}},
        mode="realtime",
        speed=1.0,
        settings={},
        dropped={"stale": 2},
        step_timeouts=0,
        watchdog_stops=3,
    )
    a0, a1 = rep["agents"]["0"], rep["agents"]["1"]
    assert rep["sense_act_ms"]["count"] == 3 and a1["sense_act_ms"]["count"] == 3
    assert a0["sense_act_ms"]["count"] == 0 and a1["sense_act_ms"]["max"] == pytest.approx(3.0)
    assert a0["summary_received"] and not a1["summary_received"] and a1["ticks"] is None
    assert rep["missed_deadlines_total"] == 4 and rep["pose_age_ms_p99_max_over_agents"] == 7.0
    assert rep["watchdog_stops"] == 3 and rep["worldsim_dropped"] == {"stale": 2}
