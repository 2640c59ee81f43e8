"""Spatial interest (zenform.nodes.interest, docs/interest.md).

An agent hears only the grid cells within reach = R + margin of itself. It is
exact for the paper's law (V = 0 beyond R): lockstep with interest equals
lockstep without it and the reference simulator, and the robots a lockstep
agent waits for are decided from what it heard, the same in every run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.conftest import SCENARIOS, small_raw
from zenform.config.scenario import apply_overrides, load_scenario, parse_scenario
from zenform.config.settings import RunSettings
from zenform.law.simulate import Trajectory, simulate
from zenform.nodes.agent import AgentNode, _Heard
from zenform.nodes.inproc import run_inproc
from zenform.nodes.interest import InterestGrid, interest_of
from zenform.outputs.recording import load_record
from zenform.transport.memory import InMemoryBus
from zenform.transport.wire import Keys, Pose, encode
from zenform.transport.zenoh_bus import free_tcp_port, make_config, open_bus

GRID = InterestGrid(cell=1.6, reach=3.2, wait=2.2, range=1.2)


@settings(max_examples=300, deadline=None)
@given(
    x=st.floats(-50, 50),
    y=st.floats(-50, 50),
    dx=st.floats(-4, 4),
    dy=st.floats(-4, 4),
    cell=st.floats(0.2, 4.0),
)
def test_cells_around_cover_exactly_the_disk(x, y, dx, dy, cell):
    g = InterestGrid(cell=cell, reach=3.2, wait=2.2, range=1.2)
    cells = g.cells_around(x, y)
    inside = dx * dx + dy * dy <= g.reach**2
    if inside:  # every point within reach lies in a subscribed cell
        assert g.cell_of(x + dx, y + dy) in cells
    for cx, cy in cells:  # and no cell is subscribed whose square is out of reach
        nx = min(max(x, cx * cell), (cx + 1) * cell)
        ny = min(max(y, cy * cell), (cy + 1) * cell)
        assert math.hypot(nx - x, ny - y) <= g.reach + 1e-9


def test_interest_follows_the_scenario() -> None:
    sc = load_scenario(SCENARIOS / "paper.toml")
    g = interest_of(sc)
    assert g is not None and g.reach == pytest.approx(1.2 + 2.0) and g.wait < g.reach
    off = parse_scenario({**small_raw(), "runtime": {"interest": False}})
    assert interest_of(off) is None
    delayed = parse_scenario({**small_raw(), "network": {"delay": 0.05}})
    assert interest_of(delayed) is None  # unlimited bases: how far a late pose is off is unbounded


def _impaired(network: dict, v_max: float | None = 2.0):
    raw = small_raw()
    if v_max is not None:
        raw["control"] = {**raw.get("control", {}), "v_max": v_max}
    return interest_of(parse_scenario({**raw, "network": network}))


def test_interest_under_impairment_widens_its_margin_by_the_hold() -> None:
    base = _impaired({})
    assert base is not None and base.hold == 0.0
    pose = {"kinds": {"neighbour_pose": {"delay": 0.1, "jitter": 0.02, "jitter_dist": "uniform"}}}
    g = _impaired(pose)
    assert g is not None and g.hold == pytest.approx(0.12)
    assert g.reach == pytest.approx(base.reach + 2 * 2.0 * 0.12)
    assert g.wait == pytest.approx(base.wait + 2.0 * 0.12)
    # losses, duplicates and late commands or leader states move no pose: the margin stays
    kinds = {"neighbour_pose": {"loss": 0.3, "duplicate": 0.1}, "command": {"delay": 0.2}}
    lossy = _impaired({"kinds": {**kinds, "leader": {"loss": 0.5, "delay": 0.3}}})
    assert lossy is not None and lossy.reach == base.reach
    assert _impaired(pose, v_max=None) is None  # no speed bound
    normal = {"kinds": {"neighbour_pose": {"delay": 0.1, "jitter": 0.01}}}
    assert _impaired(normal) is None  # no bound on the hold
    assert _impaired({"kinds": {"own_pose": {"loss": 0.1}}}) is None  # the own position jumps


def test_lockstep_with_interest_equals_without_under_impairment(paper_short, tmp_path):
    """Bases at 2 m/s, neighbour poses late, jittered, reordered, lost and
    duplicated: the widened margin keeps interest exact, and each step's
    impairment draws do not depend on which earlier poses were routed."""
    net = {
        "delay": 0.1,
        "jitter": 0.03,
        "jitter_dist": "uniform",
        "loss": 0.2,
        "duplicate": 0.05,
        "reorder": 0.1,
        "burst": {"p_enter": 0.02, "p_exit": 0.5},
    }
    raw = {**paper_short, "control": {**paper_short["control"], "v_max": 2.0}}
    raw["scenario"] = {**raw["scenario"], "duration": 8.0}
    raw["network"] = {"kinds": {"neighbour_pose": net}}
    on = parse_scenario(raw)
    off = parse_scenario({**raw, "runtime": {"interest": False}})
    assert interest_of(on) is not None
    with_interest, lat = _lockstep(on, tmp_path / "on")
    without, lat_off = _lockstep(off, tmp_path / "off")
    _equal(with_interest, without)
    assert with_interest.frozen.any()  # robots were inside each other's APF ranges
    assert lat["in_range_unheard_total"] == 0
    agents = lat["agents"].values()
    assert all(a["interest"] for a in agents) and sum(a["redeclares"] for a in agents) > 15
    # impairment did its work, and a pose lost on a link is lost with or without
    # interest (the same draws), which counts no loss for steps it did not route
    assert lat["lost_total"] > 0
    for i, a in lat["agents"].items():
        b = lat_off["agents"][i]["lost"]["per_link"]
        links = a["lost"]["per_link"]
        assert all(n <= b.get(k, 0) for k, n in links.items()), (i, links, b)
    ages = [a["pose_age_sim_ms"]["p50"] for a in [*agents, *lat_off["agents"].values()]]
    assert min(ages) >= 100.0


def _lockstep(sc, out: Path) -> tuple[Trajectory, dict]:
    world = run_inproc(sc, RunSettings(mode="lockstep"), out)
    assert world.done and world.step_timeouts == 0
    tr, bad = load_record(out)
    assert bad == 0
    return tr, json.loads((out / "latency.json").read_text())


def _equal(a: Trajectory, b: Trajectory) -> None:
    assert a.t.shape == b.t.shape
    for f in Trajectory.FIELDS:
        assert np.allclose(getattr(a, f), getattr(b, f), atol=1e-9, rtol=0, equal_nan=True), f


@pytest.fixture(scope="module")
def paper_short():
    """The paper's first 12 s: the barrier crossing, where robots are close and fast."""
    raw = apply_overrides(
        __import__("tomllib").loads((SCENARIOS / "paper.toml").read_text()),
        ["scenario.duration=12.0"],
    )
    return raw


def test_lockstep_with_interest_equals_without_and_the_reference(paper_short, tmp_path):
    on = parse_scenario(paper_short)
    off = parse_scenario({**paper_short, "runtime": {"interest": False}})
    ref = simulate(on)
    with_interest, lat = _lockstep(on, tmp_path / "on")
    without, _ = _lockstep(off, tmp_path / "off")
    _equal(with_interest, ref)
    _equal(without, ref)
    assert ref.frozen.any()  # robots were inside each other's APF ranges
    assert lat["in_range_unheard_total"] == 0
    agents = lat["agents"].values()
    assert all(a["interest"] for a in agents)
    assert sum(a["redeclares"] for a in agents) > 15  # cells were handed over as robots moved
    assert lat["lost_total"] == 0  # a robot out of reach for a while is no loss


def test_robots_crossing_many_cells_fast_stay_exact(paper_short, tmp_path):
    """Cells of 1 m: at up to 13 m/s a robot crosses a cell every few steps."""
    raw = {**paper_short, "runtime": {"interest_cell": 1.0}}
    raw["scenario"] = {**raw["scenario"], "duration": 8.0}
    sc = parse_scenario(raw)
    ref = simulate(sc)
    tr, lat = _lockstep(sc, tmp_path)
    _equal(tr, ref)
    assert float(np.max(np.abs(ref.v))) > 5.0  # fast indeed
    redeclares = [a["redeclares"] for a in lat["agents"].values()]
    assert max(redeclares) > 20 and lat["in_range_unheard_total"] == 0


def test_two_lockstep_runs_wait_for_the_same_robots(tmp_path):
    raw = small_raw(n=6, duration=6.0, obstacles=[[-2.0, 0.0]])
    sc = parse_scenario(raw)
    waits: list[list[tuple[int, ...]]] = []
    for k in range(2):
        seen: list[tuple[int, ...]] = []

        def grab(now, world, agents, leader, seen=seen):
            a = agents[0]
            if a.next_step > len(seen):  # one entry per computed step
                seen.append(tuple(sorted(a.neighbours)))

        run_inproc(sc, RunSettings(mode="lockstep"), tmp_path / str(k), hook=grab)
        waits.append(seen)
    assert waits[0] == waits[1] and len(waits[0]) > 100
    assert len(set(waits[0])) > 1  # the set changes as the robots move


def test_a_reach_below_r_breaks_exactness_and_is_counted(tmp_path, paper_short):
    """The checks above can fail: agents that hear and wait for less than R
    (injected into a running lockstep) leave the reference and count the robots
    they first heard already within R."""
    raw = {**paper_short}
    raw["scenario"] = {**raw["scenario"], "duration": 6.0}
    sc = parse_scenario(raw)
    short = InterestGrid(cell=0.3, reach=0.9, wait=0.8, range=1.2)

    def shrink(now, world, agents, leader):
        for a in agents:
            if a.grid is not short:
                a.grid = short
                a._follow(*a._position(), force=True)

    world = run_inproc(sc, RunSettings(mode="lockstep"), tmp_path, hook=shrink)
    assert world.done
    tr, _ = load_record(tmp_path)
    ref = simulate(sc)
    assert float(np.max(np.abs(tr.pose - ref.pose))) > 1e-3
    lat = json.loads((tmp_path / "latency.json").read_text())
    assert lat["in_range_unheard_total"] > 0


def test_realtime_with_interest_equals_without(tmp_path, paper_short):
    """In-memory realtime is deterministic (each node ticks on its schedule
    exactly): hearing only the cells within reach changes nothing while robots
    close in by less than the margin between two poses; with the bases at
    2 m/s (as in make demo) that holds with room to spare (docs/interest.md)."""
    raw = {**paper_short, "control": {**paper_short["control"], "v_max": 2.0}}
    raw["scenario"] = {**raw["scenario"], "duration": 4.0}
    runs = []
    for name, rt in (("on", {}), ("off", {"interest": False})):
        sc = parse_scenario({**raw, "runtime": rt})
        world = run_inproc(sc, RunSettings(mode="realtime", speed=1.0), tmp_path / name)
        assert world.done
        runs.append(load_record(tmp_path / name)[0])
        lat = json.loads((tmp_path / name / "latency.json").read_text())
        assert lat["in_range_unheard_total"] == 0
    _equal(runs[0], runs[1])


def _agent(hub, sc, robot: int, keys: Keys) -> AgentNode:
    a = AgentNode(hub.client(), keys, sc, robot, RunSettings())
    a.obstacles = np.zeros((0, 4))
    assert a.start()
    return a


def test_a_silent_neighbour_in_range_stays_a_body_after_a_handover():
    """Robot 1 is heard in a cell, then falls silent (its agent dies): when robot
    0 moves on and re-chooses its cells, the dead neighbour is kept where it stopped."""
    raw = small_raw(n=2)
    raw["robots"]["poses"] = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]
    del raw["robots"]["random_poses"]
    sc = parse_scenario(raw)
    hub = InMemoryBus.create_hub()
    keys = Keys("zenform/silent")
    a = _agent(hub, sc, 0, keys)
    g = a.grid
    assert g is not None
    other = hub.client()
    token = other.liveliness_token(keys.alive(1))
    p1 = Pose(robot=1, step=1, t=0.01, x=2.0, y=0.0, theta=0.0, t_wall=0.0)
    other.publish(keys.cell_pose(1, g.cell_of(2.0, 0.0)), encode(p1))
    a.poll(0.0)
    assert a.neighbours[1].msg.x == 2.0
    token.close()
    a.poll(0.1)
    # robot 0 drives 3 m away: its cells change, robot 1 is dead and stays a body
    odom = Pose(robot=0, step=50, t=0.5, x=-3.0, y=0.0, theta=0.0, t_wall=0.5)
    hub.client().publish(keys.odom(0), encode(odom))
    a.poll(0.5)
    a._before_command(50)
    assert a.stats.redeclares >= 2 and 1 in a.dead and a.neighbours[1].msg.x == 2.0
    a.close()


def test_a_live_neighbour_that_left_is_forgotten_in_realtime():
    raw = small_raw(n=2)
    sc = parse_scenario(raw)
    hub = InMemoryBus.create_hub()
    keys = Keys("zenform/left")
    a = _agent(hub, sc, 0, keys)
    g = a.grid
    assert g is not None
    x0, y0 = a._position()
    far = (x0 + g.wait + 0.5, y0)
    odom = Pose(robot=0, step=0, t=0.0, x=x0, y=y0, theta=0.0, t_wall=0.0)
    hub.client().publish(keys.odom(0), encode(odom))
    p1 = Pose(robot=1, step=0, t=0.0, x=far[0], y=far[1], theta=0.0, t_wall=0.0)
    hub.client().publish(keys.cell_pose(1, g.cell_of(*far)), encode(p1))
    a.poll(0.0)
    assert 1 in a.neighbours
    a._forget_far(0.01)  # heard just now: kept
    assert 1 in a.neighbours
    a._forget_far(1.0)  # not heard for a second, beyond the wait radius: it left
    assert 1 not in a.neighbours
    a.close()


@pytest.mark.zenoh
def test_cell_keys_of_two_namespaces_never_cross():
    port = free_tcp_port()
    ends = [f"tcp/127.0.0.1:{port}"]
    router = open_bus(make_config("router", listen=ends, extra={"scouting/delay": 0}))
    b = open_bus(make_config("client", connect=ends), connect_timeout=10)
    c = open_bus(make_config("client", connect=ends), connect_timeout=10)
    try:
        ka, kb = Keys("zenform/run-a"), Keys("zenform/run-b")
        seen: list[str] = []
        b.subscribe(ka.cell_poses((1, -2)), lambda key, payload: seen.append(key))
        b.subscribe(ka.all_poses(), lambda key, payload: seen.append("all:" + key))
        deadline = time.monotonic() + 10
        while len(seen) < 2 and time.monotonic() < deadline:
            c.publish(ka.cell_pose(3, (1, -2)), b"x")
            time.sleep(0.1)
        for i in range(5):
            c.publish(kb.cell_pose(i, (1, -2)), b"x")  # run b, same cell: never seen
            c.publish(ka.cell_pose(i, (1, -1)), b"x")  # run a, another cell: only by "all"
        time.sleep(0.3)
        assert set(seen) >= {ka.cell_pose(3, (1, -2)), "all:" + ka.cell_pose(3, (1, -2))}
        assert not [s for s in seen if "run-b" in s]
        assert not [s for s in seen if s.endswith("/1/-1/robot/0/pose") and s[:4] != "all:"]
    finally:
        for bus in (c, b, router):
            bus.close()


def test_in_range_unheard_leaves_out_the_first_poses_of_the_run():
    """A neighbour first heard within R is counted; not when its pose is one of
    the run's first, which a delaying network holds from every agent whatever
    their cells (docs/interest.md, "What is measured")."""
    sc = parse_scenario(small_raw(n=2))
    a = _agent(InMemoryBus.create_hub(), sc, 0, Keys("zenform/first"))
    assert a.grid is not None
    a.grid = dataclasses.replace(a.grid, hold=0.1)  # poses held up to 0.1 s
    near = 0.5 * float(sc.range[0])

    def first_heard(t_sent: float, t_own: float) -> int:
        own = Pose(robot=0, step=0, t=t_own, x=0.0, y=0.0, theta=0.0, t_wall=0.0)
        a.odom = _Heard(own, t_own)
        heard = Pose(robot=1, step=0, t=t_sent, x=near, y=0.0, theta=0.0, t_wall=0.0)
        a._first_heard(heard, None)
        return a.stats.in_range_unheard

    assert first_heard(0.0, 0.1) == 0  # sent as the run started, held 0.1 s
    assert first_heard(1.0, 1.1) == 1  # later: in range, and not heard before
    assert first_heard(1.0, 1.5) == 1  # older than any hold: where it was, not is
    a.close()


def test_an_agent_worldsim_skipped_waits_next_step_only_for_robots_in_range(tmp_path):
    """worldsim times out on a paused agent and skips its steps; when it goes on,
    its step k − 1 position is its odometry of k − 1, so it waits for the robots
    near it, not for all (out of reach they never come: a second step timeout)."""
    raw = small_raw(n=6, duration=3.0, dt=0.02)
    raw["faults"] = [{"at": 1.0, "kind": "stop_agent", "robot": 2, "duration": 0.5}]
    sc = parse_scenario(raw)
    settings = RunSettings(mode="lockstep", step_timeout=0.05, watchdog=0.1)
    world = run_inproc(sc, settings, tmp_path)
    assert world.step_timeouts > 0  # worldsim did skip the paused agent's steps
    waited_out = {i: s["waits_timed_out"] for i, s in world.summaries.items()}
    assert len(waited_out) == 6 and not any(waited_out.values()), waited_out
    tr, _ = load_record(tmp_path)
    assert np.any(tr.v[tr.t > 1.6, 2] != 0.0)  # and it drives again
