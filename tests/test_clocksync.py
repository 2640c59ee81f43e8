"""Clock offsets to worldsim (zenform/nodes/clocksync.py; docs/wire.md, "Clocks")."""

from __future__ import annotations

import pytest

from tests.conftest import small_raw
from zenform.config.scenario import parse_scenario
from zenform.config.settings import RunSettings
from zenform.nodes.agent import AgentNode
from zenform.nodes.clocksync import MISSES, RETRY_PAUSE, ClockOffset, best_offset, measure
from zenform.nodes.leader import LeaderNode
from zenform.nodes.world import WorldNode
from zenform.transport.memory import InMemoryBus
from zenform.transport.wire import Control, Keys, LeaderState, Pose, decode, encode

T = 1_765_800_000.0  # worldsim's wall clock in these tests
SKEW = 5.0  # the other host's clock is this far behind worldsim's


def test_the_shortest_round_trip_decides_and_a_small_offset_is_zero():
    # (sent, worldsim's stamp, received): the second trip is the shortest
    samples = [(0.0, 10.4, 0.2), (1.0, 11.02, 1.02), (2.0, 12.5, 2.3)]
    off = best_offset(samples)
    assert off.offset == pytest.approx(10.01) and off.error == pytest.approx(0.01)
    # an offset within its error bound cannot be told from 0: one host, one clock
    same_host = best_offset([(0.0, 0.0001, 0.0004)])
    assert same_host.offset == 0.0 and same_host.error == pytest.approx(0.0002)
    assert not best_offset([]).measured


def _world(tmp_path, hub, keys, sc):
    world = WorldNode(hub.client(), keys, sc, RunSettings(mode="realtime"), tmp_path)
    world.inbox.clock = lambda: T
    world.start(T)
    return world


def test_an_agent_on_a_skewed_host_reads_the_run_on_worldsims_clock(tmp_path):
    hub = InMemoryBus.create_hub()
    keys = Keys("zenform/clock")
    sc = parse_scenario(small_raw(n=2))
    _world(tmp_path, hub, keys, sc)
    a = AgentNode(hub.client(), keys, sc, 0, RunSettings(mode="realtime"))
    a.inbox.clock = lambda: T - SKEW  # its host's clock
    assert a.start()
    assert a.offset.offset == pytest.approx(SKEW) and a.offset.measured
    # worldsim's start: t = 0 at its wall time T + 0.5
    start = {**RunSettings(mode="realtime").to_params(), "wall0": T + 0.5}
    hub.client().publish(keys.control(), encode(Control(command="start", params=start)))
    a.poll(T - SKEW)
    assert a.started
    # 1.5 s later on worldsim's clock is 1.0 s of run time, whatever the agent's clock says
    assert a._run_time(T + 1.5 - SKEW) == pytest.approx(1.0)
    # its ticks are scheduled on its own clock
    assert a.anchor() == pytest.approx(T + 0.5 - SKEW + a.settings.agent_phase * a.control_period())
    # a neighbour's pose stamped on worldsim's clock at T + 1.0, heard 0.2 s later
    pose = Pose(robot=1, step=100, t=1.0, x=3.0, y=0.0, theta=0.0, t_wall=T + 1.0)
    hub.client().publish(keys.pose(1), encode(pose))
    odom = Pose(robot=0, step=100, t=1.0, x=0.0, y=0.0, theta=0.0, t_wall=T + 1.0)
    hub.client().publish(keys.odom(0), encode(odom))
    lead = hub.client()
    lead.publish(keys.leader(), encode(LeaderState(step=100, t=1.0, x=0, y=0, theta=0, v=0, w=0)))
    a.poll(T + 1.2 - SKEW)
    a.tick(T + 1.2 - SKEW)
    assert a.stats.pose_age_wall.summary()["max"] == pytest.approx(
        200.0, abs=1e-3
    )  # ms (epoch floats: ~0.1 µs)
    summary = a.summary(T + 1.3 - SKEW).values
    assert summary["clock_offset_ms"] == pytest.approx(1e3 * SKEW)


def test_the_leader_publishes_the_run_time_of_worldsims_clock(tmp_path):
    hub = InMemoryBus.create_hub()
    keys = Keys("zenform/clock")
    sc = parse_scenario(small_raw(n=2))
    _world(tmp_path, hub, keys, sc)
    ld = LeaderNode(hub.client(), keys, sc, RunSettings(mode="realtime"))
    ld.inbox.clock = lambda: T - SKEW
    ld.start()
    start = {**RunSettings(mode="realtime").to_params(), "wall0": T}
    hub.client().publish(keys.control(), encode(Control(command="start", params=start)))
    ld.poll(T - SKEW)
    assert ld.offset.offset == pytest.approx(SKEW)
    got = []
    hub.client().subscribe(keys.leader(), lambda key, data: got.append(data))
    ld.tick(T + 2.0 - SKEW)  # 2 s into the run on worldsim's clock
    assert decode(got[-1], LeaderState).t == pytest.approx(2.0)


def test_no_worldsim_means_no_offset_after_a_few_paused_tries():
    hub = InMemoryBus.create_hub()
    asked, paused = [], []
    bus = hub.client()
    real = bus.query
    bus.query = lambda *a, **kw: asked.append(a) or real(*a, **kw)  # type: ignore[method-assign]
    off = measure(bus, Keys("zenform/none"), lambda: T, timeout=0.01, pause=paused.append)
    assert off == ClockOffset() and not off.measured
    assert len(asked) == MISSES and paused == [RETRY_PAUSE] * MISSES


def test_a_worldsim_declared_after_the_first_try_is_still_measured(tmp_path):
    # the first queries find no world/time yet (come back empty at once): the
    # node pauses and asks again
    hub = InMemoryBus.create_hub()
    keys = Keys("zenform/late")
    sc = parse_scenario(small_raw(n=2))
    bus = hub.client()
    tries = []

    def pause(s: float) -> None:
        tries.append(s)
        if len(tries) == 2:
            _world(tmp_path, hub, keys, sc)

    off = measure(bus, keys, lambda: T - SKEW, pause=pause)
    assert off.measured and off.offset == pytest.approx(SKEW) and len(tries) == 2


def test_a_time_reply_a_day_off_is_no_worldsims(tmp_path):
    """A forged world/time queryable answering 1e9 s ahead once shifted every
    stamp of the agents that heard it first; such a reply is dropped
    (counted), and worldsim's reply of the same round is taken."""
    from zenform.nodes.clocksync import MAX_OFFSET
    from zenform.transport.wire import Clock, DropCounter

    hub = InMemoryBus.create_hub()
    keys = Keys("zenform/forged")
    forged = Clock(step=0, t=0.0, running=True, t_wall=T + 1e9)
    hub.client().queryable(keys.time(), lambda key, req: encode(forged))
    drops = DropCounter()
    no_world = measure(hub.client(), keys, lambda: T, timeout=0.01, drops=drops, pause=id)
    assert not no_world.measured and drops["clock_offset"] == MISSES
    _world(tmp_path, hub, keys, parse_scenario(small_raw(n=2)))  # worldsim answers too
    off = measure(hub.client(), keys, lambda: T - SKEW)
    assert off.offset == pytest.approx(SKEW)  # whichever reply came first
    near = Clock(step=0, t=0.0, running=True, t_wall=T + 0.9 * MAX_OFFSET)
    hub2 = InMemoryBus.create_hub()
    hub2.client().queryable(keys.time(), lambda key, req: encode(near))
    assert measure(hub2.client(), keys, lambda: T).offset == pytest.approx(0.9 * MAX_OFFSET)
