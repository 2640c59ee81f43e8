"""Hostile and broken input from a plain client: every node survives, drops and counts it.

Node-level tests run the real nodes on the in-memory bus (a lockstep driver
like zenform.nodes.inproc's, with the run token) and inject with a sibling
hub client; the Zenoh tests launch a real run and inject from a plain
session on its router.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from tests.conftest import SCENARIOS, finish_run, launch_run, small_raw
from zenform.config.scenario import Scenario, load_scenario, parse_scenario
from zenform.config.settings import RunSettings
from zenform.law.kinematics import V_BOUND
from zenform.nodes.agent import AgentNode
from zenform.nodes.inbox import LIMIT
from zenform.nodes.inproc import run_inproc
from zenform.nodes.leader import LeaderNode
from zenform.nodes.world import WorldNode
from zenform.outputs.recording import load_record
from zenform.transport.memory import InMemoryBus
from zenform.transport.wire import (
    MAX_FLOAT,
    MAX_STEP,
    Clock,
    Command,
    Control,
    Keys,
    LeaderState,
    Pose,
    Telemetry,
    decode,
    encode,
)

NS = "zenform/hostile"
KEYS = Keys(NS)
TOKEN = "0123456789abcdef0123456789abcdef"

Inject = Callable[[float, WorldNode, list[AgentNode], LeaderNode, InMemoryBus], None]


def _lockstep(
    sc: Scenario,
    out: Path,
    inject: Inject | None = None,
    token: str | None = TOKEN,
    settings: RunSettings | None = None,
) -> tuple[WorldNode, list[AgentNode], LeaderNode]:
    """A lockstep run of the real nodes in memory, `inject` called every round
    with a plain client of the hub."""
    settings = settings or RunSettings(mode="lockstep")
    hub = InMemoryBus.create_hub()
    clock = [1000.0]
    world = WorldNode(hub.client(), KEYS, sc, settings, out, report=False, run_token=token)
    leader = LeaderNode(hub.client(), KEYS, sc, settings, run_token=token)
    agents = [
        AgentNode(hub.client(), KEYS, sc, i, settings, run_token=token) for i in range(sc.n_robots)
    ]
    evil = hub.client()
    nodes: list[Any] = [world, leader, *agents]
    for node in nodes:
        node.inbox.clock = lambda: clock[0]
    world.start(clock[0])
    leader.start()
    for a in agents:
        assert a.start()
    rounds = 0
    while not world.done and rounds < 200_000:  # bounded: a stuck run fails below
        for node in nodes:
            node.poll(clock[0])
        if inject is not None:
            inject(clock[0], world, agents, leader, evil)
        clock[0] += 1e-4
        rounds += 1
    for node in nodes:
        node.close()
    assert world.done, "the run did not finish"
    return world, agents, leader


def _scenario(**control: Any) -> Scenario:
    return parse_scenario(small_raw(n=4, duration=1.5, **control))


def _once(at_step: int, fn: Callable[[WorldNode, InMemoryBus], None]) -> Inject:
    """An injection made once, in the first round where worldsim is at `at_step`."""
    done = [False]

    def inject(now, world, agents, leader, evil):
        if not done[0] and world.step == at_step:
            done[0] = True
            fn(world, evil)

    return inject


def _events(out: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory: pytest.TempPathFactory) -> np.ndarray:
    out = tmp_path_factory.mktemp("undisturbed")
    _lockstep(_scenario(), out)
    return load_record(out)[0].pose


# --- item 1: a finite command that overflows the integrator ------------------------


def test_a_huge_command_is_clamped_to_v_max_and_touches_no_other_robot(tmp_path):
    sc = _scenario(v_max=2.0)
    k = 50

    def forge(world, evil):
        # a step ahead: worldsim holds it over robot 0's own command of step k (a
        # second command of the step held would be dropped as a duplicate)
        s = world.step + 1
        cmd = Command(robot=0, step=s, t=s * sc.dt, v=1e9, w=1e-5, t_sense_wall=0)
        evil.publish(KEYS.cmd(0), encode(cmd))

    world, _, _ = _lockstep(sc, tmp_path, _once(k, forge))
    pose = load_record(tmp_path)[0].pose  # (steps, n, 3)
    assert np.isfinite(pose).all()
    moved = np.hypot(*(pose[k + 1, 0, :2] - pose[k, 0, :2]))
    assert 1.9 * sc.dt < moved <= 2.0 * sc.dt + 1e-12  # the forged command, clamped
    ref = tmp_path / "ref"
    ref.mkdir()
    _lockstep(sc, ref)
    base = load_record(ref)[0].pose
    # the others never saw robot 0 come near: their own paths are the undisturbed ones
    assert np.abs(pose[:, 1:] - base[:, 1:]).max() < 1e-9
    assert np.abs(pose[: k + 1] - base[: k + 1]).max() == 0.0
    clamped = [e for e in _events(tmp_path) if e["kind"] == "command_clamped"]
    assert [e["robot"] for e in clamped] == [0]
    lat = json.loads((tmp_path / "latency.json").read_text())
    assert lat["commands_clamped"] == world.physics.clamped >= 1
    assert lat["command_bounds"]["v_max"] == 2.0


def test_a_command_of_the_wires_largest_v_without_v_max_stays_within_the_physical_bound(
    tmp_path,
):
    """v = MAX_FLOAT (1e12, the most the wire carries; 1e308 is refused there)."""
    sc = _scenario()
    k = 40

    def forge(world, evil):
        s = world.step + 1  # ahead of robot 2's own (test above)
        cmd = Command(robot=2, step=s, t=s * sc.dt, v=MAX_FLOAT, w=1e-5, t_sense_wall=0)
        evil.publish(KEYS.cmd(2), encode(cmd))

    world, _, _ = _lockstep(sc, tmp_path, _once(k, forge))
    pose = load_record(tmp_path)[0].pose
    assert np.isfinite(pose).all()
    moved = np.hypot(*(pose[k + 1, 2, :2] - pose[k, 2, :2]))
    assert 0.99 * V_BOUND * sc.dt < moved <= V_BOUND * sc.dt + 1e-9
    assert world.physics.clamped == 1


# --- item 2: a step from the future ----------------------------------------------------


@pytest.mark.parametrize("what", ["command", "odom", "pose", "leader", "clock"])
def test_a_message_stamped_max_step_is_dropped_as_future(tmp_path, undisturbed, what):
    sc = _scenario()

    def forge(world, evil):
        big = MAX_STEP
        if what == "command":
            m = Command(robot=1, step=big, t=1.0, v=0.5, w=0.0, t_sense_wall=0)
            evil.publish(KEYS.cmd(1), encode(m))
        elif what == "odom":
            evil.publish(KEYS.odom(2), encode(Pose(robot=2, step=big, t=1.0, x=9, y=9, theta=0)))
        elif what == "pose":
            evil.publish(KEYS.pose(3), encode(Pose(robot=3, step=big, t=1.0, x=9, y=9, theta=0)))
        elif what == "leader":
            m = LeaderState(step=big, t=1.0, x=9.0, y=9.0, theta=0.0, v=0.0, w=0.0)
            evil.publish(KEYS.leader(), encode(m))
        else:
            evil.publish(KEYS.clock(), encode(Clock(step=big, t=1.0, running=True)))

    world, agents, leader = _lockstep(sc, tmp_path, _once(30, forge))
    pose = load_record(tmp_path)[0].pose
    assert np.array_equal(pose, undisturbed)  # every later real message was used
    future = {
        "command": world.drops["future"],
        "odom": agents[2].drops["future"],
        "pose": sum(a.drops["future"] for a in agents if a.i != 3),
        "leader": world.drops["future"] + sum(a.drops["future"] for a in agents),
        "clock": leader.drops["future"],
    }
    want = {"command": 1, "odom": 1, "pose": 3, "leader": 5, "clock": 1}
    assert future[what] == want[what]


def test_a_step_within_the_window_is_accepted(tmp_path):
    """The window is a bound, not a filter of everything ahead: a step two
    ahead of the receiver's is taken (and then overtaken by the real ones)."""
    sc = _scenario()

    def forge(world, evil):
        m = LeaderState(step=world.step + 2, t=1.0, x=0.5, y=0.0, theta=0.0, v=0.0, w=0.0)
        evil.publish(KEYS.leader(), encode(m))

    world, agents, _ = _lockstep(sc, tmp_path, _once(30, forge))
    assert world.drops["future"] == 0 and all(a.drops["future"] == 0 for a in agents)


# --- finite but huge: what a receiver computes from it must not overflow --------------
# (a review's attacks on a live run: each killed agents, the leader or worldsim)

BIG = MAX_FLOAT  # the largest float the wire carries


def _big(what: str, world: WorldNode, evil: InMemoryBus) -> None:
    s = world.step + 20  # ahead: held (and used) until the real step-s message
    at = {"step": s, "t": s * world.sc.dt}
    if what == "pose":  # its square overflowed in every agent that heard it
        m: Any = Pose(robot=1, **at, x=BIG, y=BIG, theta=0.0, v=BIG, w=BIG)
        evil.publish(KEYS.pose(1), encode(m))
    elif what == "odom":  # the agent's own: its cell-following squared it
        evil.publish(KEYS.odom(0), encode(Pose(robot=0, **at, x=BIG, y=-BIG, theta=0.0)))
    elif what == "pose_stamps":  # an infinite age, then its own telemetry refused it
        m = Pose(robot=1, step=s, t=BIG, t_wall=-BIG, x=0.0, y=0.0, theta=0.0)
        evil.publish(KEYS.pose(1), encode(m))
    elif what == "telemetry":  # the age histogram's bin index overflowed at the end
        m = Telemetry(robot=0, **at, values={"pose_age_ms": BIG, "pose_age_sim_ms": -BIG})
        evil.publish(KEYS.telemetry(0), encode(m))
    elif what == "leader":  # the law's output from it, then its error, passed the bound
        m = LeaderState(**at, x=BIG, y=-BIG, theta=BIG, v=BIG, w=BIG)
        evil.publish(KEYS.leader(), encode(m))


@pytest.mark.parametrize("what", ["pose", "odom", "pose_stamps", "telemetry", "leader"])
def test_the_largest_values_the_wire_carries_kill_no_node(tmp_path, what):
    """Each of these killed a process of a live run when its floats were 1e308
    (now refused by the wire, below); at the wire's bound every node runs to
    the end, and worldsim writes its results."""
    sc = _scenario()
    world, agents, leader = _lockstep(sc, tmp_path, _once(30, lambda w, e: _big(what, w, e)))
    assert world.recorder.samples == sc.n_steps
    assert all(a.stopped for a in agents) and leader.stopped
    for name in ("latency.json", "metrics.json"):
        assert json.loads((tmp_path / name).read_text())
    assert np.isfinite(load_record(tmp_path)[0].pose).all()
    assert world.bus.callback_errors == 0 and not any(a.bus.callback_errors for a in agents)


def test_a_forged_clock_time_does_not_move_the_lockstep_leader(tmp_path):
    """The leader published the state of a forged clock's t (1e12 put it
    past the wire's bound, whose refusal killed it): it takes the step's time."""
    sc = _scenario()
    heard: list[LeaderState] = []

    def inject(now, world, agents, leader, evil):
        if world.step == 30 and not heard:
            evil.subscribe(KEYS.leader(), lambda key, data: heard.append(decode(data, LeaderState)))
            evil.publish(KEYS.clock(), encode(Clock(step=31, t=BIG, running=True)))

    _lockstep(sc, tmp_path, inject)
    assert heard and all(m.t == m.step * sc.dt for m in heard)


@pytest.mark.parametrize("kind", ["pose", "odom", "leader", "telemetry", "command"])
def test_a_float_beyond_the_wires_bound_is_dropped_as_range(tmp_path, undisturbed, kind):
    sc = _scenario()
    # packed by hand: encode refuses them
    key, tag, robot, fields = {
        "pose": (KEYS.pose(1), Pose.KIND, 1, [1e308, 0.0, 0.0, 0.0, 0.0]),
        "odom": (KEYS.odom(0), Pose.KIND, 0, [0.0, 1e13, 0.0, 0.0, 0.0]),
        "leader": (KEYS.leader(), LeaderState.KIND, -1, [0.0, 0.0, 0.0, 1e200, 0.0]),
        "telemetry": (KEYS.telemetry(0), Telemetry.KIND, 0, [{"pose_age_ms": 1e308}]),
        "command": (KEYS.cmd(2), Command.KIND, 2, [1e308, 0.0, 0.0, 0.0, 0.0, 0.0, False]),
    }[kind]
    raw = msgpack.packb([1, tag, robot, 31, 0.31, time.time(), *fields])

    def forge(world, evil):
        evil.publish(key, raw)

    world, agents, leader = _lockstep(sc, tmp_path, _once(30, forge))
    assert np.array_equal(load_record(tmp_path)[0].pose, undisturbed)  # as if never sent
    nodes = [world, leader, *agents]
    assert sum(n.drops["range"] for n in nodes) >= 1


def test_a_start_that_would_re_time_the_run_is_dropped(tmp_path, undisturbed):
    """A start carrying the run's token (it travels in clear) with a speed of
    1e308 killed the leader and every agent; one with other settings re-timed
    the run. Only worldsim's one start is taken."""
    sc = _scenario()

    def forge(world, evil):
        params = dict(world._start_params)
        # 1e308 is the wire's to refuse now; 1e9 gets through it to the settings' bound
        for change in ({"speed": 1e9}, {"speed": 2.0}, {"wall0": params["wall0"] + 5.0}):
            p = {**params, **change, "run_token": TOKEN}
            evil.publish(KEYS.control(), encode(Control(command="start", params=p)))

    _, agents, leader = _lockstep(sc, tmp_path, _once(20, forge))
    assert np.array_equal(load_record(tmp_path)[0].pose, undisturbed)
    assert leader.drops["bad_start"] == 3 and [a.drops["bad_start"] for a in agents] == [3] * 4


def test_a_forged_summary_or_claim_is_dropped_and_counted(tmp_path):
    """A summary whose counts are negative or beyond 2^53 ended in metrics.json
    (4.6e19 dropped messages); a claim with no token of its own got a slot
    that every such claim shares."""
    sc = _scenario()
    replies: list[list[bytes]] = []

    def forge(world, evil):
        values = {"summary": True, "dropped": 2**63 - 1, "computes": -5}
        m = Telemetry(robot=1, step=world.step, t=world.step * sc.dt, values=values)
        evil.publish(KEYS.telemetry(1), encode(m))
        for robot, params in (
            (-1, {"token": 5}),
            (-1, {"token": ""}),
            (-1, {}),
            (3, {"token": "t"}),
        ):
            claim = encode(Control(robot=robot, command="claim", params=params))
            replies.append(evil.query(KEYS.slots(), claim))

    held: dict[str, Any] = {}

    def inject(now, world, agents, leader, evil):
        if world.step == 30 and not replies:
            forge(world, evil)
        elif world.step == 32 and not held:  # the forged summary, as worldsim kept it
            held.update(world.summaries.get(1, {"none": True}))

    world, _, _ = _lockstep(sc, tmp_path, inject)
    assert world.drops["summary"] == 1 and world.drops["claim"] == 4
    assert replies == [[], [], [], []]
    assert held == {"summary": True}  # kept without its two counts


def test_a_summary_s_losses_that_are_no_counts_stop_no_run_s_end(tmp_path):
    """worldsim sums the agents' lost_* values at the end: a forged summary's
    string there raised (int("x"), or a str added to an int) and lost the
    run's latency.json and metrics.json; only counts are taken."""
    from zenform.nodes.world import WorldNode
    from zenform.transport.memory import InMemoryBus

    sc = _scenario()
    world = WorldNode(InMemoryBus(), KEYS, sc, RunSettings(mode="lockstep"), tmp_path)
    world.summaries[1] = {
        "summary": True,
        "lost_total": "x",
        "lost_pose": 1.5,
        "lost_pose_from_2": "y",
        "lost_odom": 3,
        "lost_odom_from_world": 3,
    }
    lat = world.latency()
    assert lat["agents"]["1"]["lost"] == {
        "total": 0,
        "per_kind": {"odom": 3},
        "per_link": {"odom:world->1": 3},
    }
    assert lat["lost_per_kind"]["odom"] == 3 and lat["lost_total"] == 0


# --- item 3: strings where numbers belong, and an open stop ----------------------------


def test_a_start_with_a_string_wall0_kills_no_one(tmp_path, undisturbed):
    sc = _scenario()

    def forge(world, evil):
        m = Control(command="start", params={"wall0": "x", "run_token": TOKEN})
        evil.publish(KEYS.control(), encode(m))

    _, agents, leader = _lockstep(sc, tmp_path, _once(20, forge))
    assert np.array_equal(load_record(tmp_path)[0].pose, undisturbed)
    assert leader.drops["bad_start"] == 1
    assert [a.drops["bad_start"] for a in agents] == [1, 1, 1, 1]


def test_a_start_of_a_step_beyond_the_run_kills_no_leader(tmp_path, undisturbed):
    """A lockstep leader answers the step of a start at once (a restarted one
    missed its clock): a forged start of step 2^62, the run's own settings and
    token (it travels in clear), put its state's t beyond the wire's bound,
    and its encode killed the leader."""
    sc = _scenario()

    def forge(world, evil):
        params = {**world._start_params, "run_token": TOKEN}
        evil.publish(KEYS.control(), encode(Control(command="start", params=params, step=2**62)))

    _, _, leader = _lockstep(sc, tmp_path, _once(20, forge))  # its poll raised, before
    assert np.array_equal(load_record(tmp_path)[0].pose, undisturbed)
    assert leader.published == sc.n_steps  # each step's state once, and no other


def test_a_stop_without_the_run_token_halts_no_agent(tmp_path, undisturbed):
    sc = _scenario()
    forge = _once(20, lambda w, evil: evil.publish(KEYS.control(), encode(Control(command="stop"))))
    world, agents, leader = _lockstep(sc, tmp_path, forge)
    assert np.array_equal(load_record(tmp_path)[0].pose, undisturbed)
    assert [a.drops["token"] for a in agents] == [1, 1, 1, 1]
    assert leader.drops["token"] == 1
    assert world.step_timeouts == 0  # no agent stopped answering
    lat = json.loads((tmp_path / "latency.json").read_text())
    assert all(a["drops"].get("token") == 1 for a in lat["agents"].values())


def test_without_a_token_the_same_stop_halts_the_agents(tmp_path, undisturbed):
    """The check above can fail: with no run token, the open stop is obeyed."""
    sc = _scenario()
    forge = _once(20, lambda w, evil: evil.publish(KEYS.control(), encode(Control(command="stop"))))
    quick = RunSettings(mode="lockstep", step_timeout=0.005)  # fake seconds: a short run
    world, agents, _ = _lockstep(sc, tmp_path, forge, token=None, settings=quick)
    assert all(a.stopped and a.stats.computes <= 21 for a in agents)
    assert world.step_timeouts > 0


# --- item 4: floods -------------------------------------------------------------------


def test_a_flood_of_clock_garbage_is_counted_by_the_leader(tmp_path, undisturbed):
    sc = _scenario()
    flood = 10_000

    def forge(world, evil):
        for n in range(flood):
            evil.publish(KEYS.clock(), b"\xc1" + n.to_bytes(4, "little"))

    _, _, leader = _lockstep(sc, tmp_path, _once(25, forge))
    # the in-memory bus hands all 10,000 over at once: past the inbox's limit the
    # oldest waiting are pushed out unread, and counted so
    assert leader.drops["inbox_full"] >= flood - LIMIT
    assert leader.drops["inbox_full"] + leader.drops["malformed"] == flood
    assert np.array_equal(load_record(tmp_path)[0].pose, undisturbed)


def test_a_flood_of_clocks_of_a_past_step_is_not_answered_again(tmp_path, undisturbed):
    """The lockstep leader publishes each step's state once: 1,000 forged clocks
    of step 20 (well-formed, not from the future) made it publish 1,000 states,
    and over Zenoh ~9,000 a second slowed the run to a step a second."""
    sc = _scenario()
    heard: list[int] = []

    def forge(world, evil):
        evil.subscribe(KEYS.leader(), lambda k, p: heard.append(decode(p, LeaderState).step))
        for _ in range(1000):
            evil.publish(KEYS.clock(), encode(Clock(step=20, t=0.2, running=True)))

    _lockstep(sc, tmp_path, _once(25, forge))
    assert heard and 20 not in heard and len(heard) == len(set(heard)), heard[:20]
    assert np.array_equal(load_record(tmp_path)[0].pose, undisturbed)


def test_forged_clocks_ahead_do_not_silence_the_leader(tmp_path):
    """Two forged clocks a few steps ahead (within the window): the leader answers
    them, and still every real step between (a leader that answered only steps
    above the newest answered fell silent until the real clock passed them)."""
    sc = _scenario()
    heard: set[int] = set()

    def forge(world, evil):
        evil.subscribe(KEYS.leader(), lambda k, p: heard.add(decode(p, LeaderState).step))
        for step in (30, 35):
            evil.publish(KEYS.clock(), encode(Clock(step=step, t=step * 0.01, running=True)))

    world, _, _ = _lockstep(sc, tmp_path, _once(25, forge))
    assert set(range(26, sc.n_steps)) <= heard, sorted(set(range(26, sc.n_steps)) - heard)
    assert world.step_timeouts == 0


def test_a_flood_overflowing_the_realtime_rings_is_counted(tmp_path):
    # agents on their own timer read their poses from rings (odometry-triggered
    # ones take them by callback, each decoded and counted as it comes)
    raw = small_raw(n=4, duration=1.5)
    raw["runtime"] = {"trigger": "timer"}
    sc = parse_scenario(raw)
    flood = 10_000
    seen: dict[str, Any] = {}

    def hook(now, world, agents, leader):
        if "done" not in seen and world.phase == "running" and world.step >= 30:
            seen["done"] = True
            evil = world.bus.client()
            for n in range(flood):
                evil.publish(KEYS.pose(3), b"\xc1" + n.to_bytes(4, "little"))
        seen["agents"] = agents

    world = run_inproc(sc, RunSettings(mode="realtime"), tmp_path, namespace=NS, hook=hook)
    assert world.done and world.recorder.samples == sc.n_steps
    assert np.isfinite(load_record(tmp_path)[0].pose).all()
    lat = json.loads((tmp_path / "latency.json").read_text())
    for i, a in enumerate(seen["agents"]):
        if i == 3:
            continue  # its own pose key: it does not decode what it sent
        malformed = a.drops["malformed"]
        summary = lat["agents"][str(i)]
        # each sample of the flood was either decoded (malformed) or pushed out
        # of the ring (counted); what was pushed out beyond it were real poses
        assert malformed + a.bus.ring_overflow >= flood
        assert 0 < malformed < flood
        assert summary["drops"]["malformed"] == malformed


# --- item 5 (issue 11 item 2): counted loss matches injected loss ------------------------


def test_counted_pose_loss_matches_the_injected_loss(tmp_path):
    raw = small_raw(n=4, duration=3.0)
    raw["network"] = {"kinds": {"neighbour_pose": {"loss": 0.2}}}
    # every pose routed to every agent (interest routes only the near ones:
    # tests/test_interest.py counts its losses)
    raw["runtime"] = {"interest": False}
    sc = parse_scenario(raw)
    world, agents, _ = _lockstep(sc, tmp_path)
    lat = json.loads((tmp_path / "latency.json").read_text())
    sent = sc.n_steps * (sc.n_robots - 1)  # poses each agent was sent, one per step
    for a in agents:
        counted = a.gaps.per_kind()["pose"]
        # the gaps miss only the losses after a link's last delivered pose
        assert a.net.lost - 3 * 10 <= counted <= a.net.lost
        p, sd = 0.2, math.sqrt(0.2 * 0.8 / sent)
        assert abs(counted / sent - p) < 5 * sd
        lost = lat["agents"][str(a.i)]["lost"]
        assert lost["per_kind"]["pose"] == counted
        links = lost["per_link"]
        assert sum(links.values()) == counted and len(links) == 3
        others = {j for j in range(sc.n_robots) if j != a.i}
        assert set(links) == {f"pose:{j}->{a.i}" for j in others}
        assert a.gaps.per_kind()["odom"] == 0 and a.gaps.per_kind()["leader"] == 0
    assert lat["lost_total"] == sum(a.gaps.total() for a in agents) + world.gaps.total()
    assert world.metrics["lost_messages"] == lat["lost_total"]


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize("kind", ["command", "leader", "own_pose"])
def test_counted_loss_of_every_kind_matches_the_injected_loss(tmp_path, kind, mode):
    """Commands at worldsim, the leader's states and odometry at the agents: what
    the impairment dropped is counted, on its link, within statistical bounds
    (realtime misses the drops after a link's last message, and takes back the
    holes still young at the end: it may have been sent late)."""
    raw = small_raw(n=4, duration=3.0)
    raw["network"] = {"kinds": {kind: {"loss": 0.2}}}
    raw["runtime"] = {"interest": False}
    sc = parse_scenario(raw)
    seen: dict[int, AgentNode] = {}

    def grab(now, world, agents, leader):
        seen.update({a.i: a for a in agents})

    world = run_inproc(sc, RunSettings(mode=mode), tmp_path, hook=grab)
    lat = json.loads((tmp_path / "latency.json").read_text())
    m = json.loads((tmp_path / "metrics.json").read_text())
    wire_kind = {"command": "command", "leader": "leader", "own_pose": "odom"}[kind]
    if kind == "command":  # at worldsim, one link per robot
        receivers = [(world.net.lost, lat["worldsim_lost"], 4)]
        names = {f"command:{i}->world" for i in range(4)}
    else:  # at every agent, from worldsim or the leader
        receivers = [(seen[i].net.lost, lat["agents"][str(i)]["lost"], 1) for i in range(4)]
        sender = "leader" if kind == "leader" else "world"
        names = {f"{wire_kind}:{sender}->{i}" for i in range(4)}
    p = 0.2
    for injected, lost, links in receivers:
        counted = lost["per_kind"][wire_kind]
        assert 0.75 * injected <= counted <= injected, (counted, injected)
        sent = links * sc.n_steps  # about one a step on each link
        assert abs(counted / sent - p) < 5 * math.sqrt(p * (1 - p) / sent), (counted, sent)
        assert sum(lost["per_link"].values()) == counted
    assert set(m["lost_per_link"]) == names  # every link lost some, each named
    assert m["lost_per_kind"][wire_kind] == m["lost_messages"] == lat["lost_total"]
    assert sum(n for k, n in m["lost_per_kind"].items() if k != wire_kind) == 0


def test_realtime_counts_the_injected_loss_from_the_senders_seq(tmp_path):
    """Realtime has no message per step to count gaps against: each message
    carries its sender's count on its key (seq), and the gaps in it are the loss."""
    raw = small_raw(n=4, duration=3.0)
    raw["network"] = {"kinds": {"neighbour_pose": {"loss": 0.2}}}
    raw["runtime"] = {"interest": False}
    sc = parse_scenario(raw)
    seen: dict[int, AgentNode] = {}

    def grab(now, world, agents, leader):
        seen.update({a.i: a for a in agents})

    world = run_inproc(sc, RunSettings(mode="realtime"), tmp_path, hook=grab)
    lat = json.loads((tmp_path / "latency.json").read_text())
    agents = [seen[i] for i in range(4)]
    for a in agents:
        sent = sum(b.stats.poses_sent for b in agents if b is not a)  # all routed to a
        counted = a.seqs.per_kind()["pose"]
        # the gaps miss only the losses after a link's last delivered pose
        assert a.net.lost - 3 * 10 <= counted <= a.net.lost
        p, sd = 0.2, math.sqrt(0.2 * 0.8 / sent)
        assert abs(counted / sent - p) < 5 * sd
        assert lat["agents"][str(a.i)]["lost"]["per_kind"]["pose"] == counted
        assert a.seqs.per_kind()["odom"] == 0 and a.seqs.per_kind()["leader"] == 0
    assert world.gaps.per_kind() == {"command": 0, "leader": 0}  # heard, none lost
    assert lat["lost_total"] == sum(a.seqs.total() for a in agents) > 0
    assert world.metrics["lost_messages"] == lat["lost_total"]


@pytest.mark.parametrize("loss", [0.0, 0.2])
def test_realtime_loss_under_interest_and_jitter_is_the_injected_loss(tmp_path, loss):
    """Under spatial interest a pose's seq is its cell's; with delay and jitter
    poses come late and out of order, and cells are left and heard again: only
    what the impairment dropped is counted (a cell heard again counted what it
    missed meanwhile, and reordering counted as loss, before)."""
    net = ["delay=0.1", "jitter=0.05", 'jitter_dist="uniform"', f"loss={loss}"]
    sets = ["scenario.duration=6", "control.v_max=2.0"]
    sc = load_scenario(
        SCENARIOS / "paper.toml", sets + [f"network.kinds.neighbour_pose.{n}" for n in net]
    )
    seen: dict[int, AgentNode] = {}

    def grab(now, world, agents, leader):
        seen.update({a.i: a for a in agents})

    run_inproc(sc, RunSettings(mode="realtime"), tmp_path, hook=grab)
    lat = json.loads((tmp_path / "latency.json").read_text())
    assert all(a.grid is not None and a.stats.redeclares > 5 for a in seen.values())
    for i, a in seen.items():
        counted = lat["agents"][str(i)]["lost"]["per_kind"]["pose"]
        if not loss:
            assert counted == 0, (i, counted)
        else:
            # never more than was dropped; less by the drops after a sender's last
            # pose under a cell's key before it moved on (no later one there says
            # they were sent): 70-86 % of them counted here
            assert 0.6 * a.net.lost <= counted <= a.net.lost, (i, counted, a.net.lost)


def test_a_perfect_network_counts_no_loss(tmp_path):
    world, agents, _ = _lockstep(_scenario(), tmp_path)
    assert world.gaps.total() == 0 and all(a.gaps.total() == 0 for a in agents)
    assert world.gaps.per_kind() == {"command": 0, "leader": 0}


# --- real Zenoh runs (items 1 and 3) ------------------------------------------------------


def _zenoh_scenario(tmp_path: Path) -> Path:
    import tomli_w

    raw = small_raw(n=3, duration=6.0, dt=0.02, v_max=2.0)
    path = tmp_path / "sc.toml"
    path.write_bytes(tomli_w.dumps(raw).encode())
    return path


@pytest.mark.zenoh
def test_hostile_messages_on_a_real_run(tmp_path):
    """A command of the wire's largest v, a string wall0, a string status t and
    an open stop, all from a plain Zenoh client on the run's router: the run
    finishes, counts them."""
    from zenform.transport.zenoh_bus import free_tcp_port, make_config, open_bus

    sc_path = _zenoh_scenario(tmp_path)
    port = free_tcp_port()
    ns = "zenform/hostile-real"
    keys = Keys(ns)
    out = tmp_path / "out"
    args = [str(sc_path), "--out", str(out), "--namespace", ns, "--run-mode", "lockstep"]
    args += ["--listen", f"tcp/127.0.0.1:{port}", "--no-rerun", "--no-report", "--quiet"]
    proc = launch_run(args)
    try:
        conf = make_config("client", connect=[f"tcp/127.0.0.1:{port}"], multicast=False)
        bus = None
        deadline = time.monotonic() + 60
        while bus is None and time.monotonic() < deadline and proc.poll() is None:
            try:
                # lossless: what is asserted is what the run does with the forged
                # messages, which "drop" loses on a machine too busy to drain the queue
                bus = open_bus(conf, connect_timeout=2.0, congestion="block")
            except Exception:
                time.sleep(0.2)
        assert bus is not None, "could not reach the run's router"
        heard: list[int] = []
        sub = bus.subscribe(keys.clock(), lambda k, p: heard.append(1))
        deadline = time.monotonic() + 60
        while len(heard) < 20 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert heard, "the run never started"
        bus.publish(keys.control(), encode(Control(command="start", params={"wall0": "x"})))
        bus.publish(keys.status(), encode(Control(command="status", params={"t": "x"})))
        bus.publish(keys.control(), encode(Control(command="stop")))
        for _ in range(5):  # the latest command of step k wins: keep forging
            cmd = Command(robot=0, step=len(heard), t=0.0, v=MAX_FLOAT, w=1e-5, t_sense_wall=0)
            bus.publish(keys.cmd(0), encode(cmd))
            time.sleep(0.05)
        sub.close()
        bus.close()
    finally:
        rc, text = finish_run(proc, timeout=180)
    assert rc == 0, text[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    lat = json.loads((out / "latency.json").read_text())
    assert "error" not in metrics
    pose = load_record(out)[0].pose
    assert pose.shape[0] == 300 and np.isfinite(pose).all()
    assert np.hypot(*np.diff(pose[:, 0, :2], axis=0).T).max() <= 2.0 * 0.02 + 1e-9
    assert lat["commands_clamped"] >= 1
    for a in lat["agents"].values():
        assert a["summary_received"] and a["drops"].get("token") == 2  # the start and the stop
    assert re.search(r"results in", text)


# A plain client that floods worldsim's four queryables once the run is on, then
# claims a slot: it prints the number of gets sent and the claim's answer.
FLOODER = r"""
import json, sys, time
import msgpack, zenoh
ep, ns, secs = sys.argv[1], sys.argv[2], float(sys.argv[3])
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([ep]))
conf.insert_json5("scouting/multicast/enabled", "false")
deadline = time.time() + 60
while True:  # the launcher's router listens once it has started
    try:
        s = zenoh.open(conf)
        break
    except zenoh.ZError:
        if time.time() > deadline:
            raise
        time.sleep(0.2)
claim = lambda token: msgpack.packb([1, 7, -1, 0, 0.0, time.time(), "claim", {"token": token}])
deadline = time.time() + 60
while time.time() < deadline and not any(r.ok for r in s.get(ns + "/world/run", timeout=1)):
    time.sleep(0.1)  # world/run answers once the run is on
t0, n, kept = time.time(), 0, []
while time.time() - t0 < secs:
    for name in ("time", "run", "obstacles", "slots"):
        payload = claim(f"f{n}") if name == "slots" else None
        kept.append(s.get(ns + "/world/" + name, payload=payload, timeout=1.0))
        n += 1
    del kept[:-2000]
    time.sleep(0.0005)
answers = [msgpack.unpackb(r.ok.payload.to_bytes())[6] for r in
           s.get(ns + "/world/slots", payload=claim("after"), timeout=5) if r.ok]
print(json.dumps({"gets": n, "claim": answers}), flush=True)
s.close()
"""


@pytest.mark.zenoh
def test_a_query_flood_on_worldsim_costs_the_run_nothing(tmp_path):
    """~3,000+ gets a second on world/time, run, obstacles and slots for 3 s
    from a plain client, mid-run in lockstep. With one Zenoh runtime thread
    worldsim's session was closed ("Unable to push non droppable network
    message"), every agent and the leader were recorded lost, and steps timed
    out; now the run is the ordinary one and worldsim still answers a claim."""
    import tomli_w

    from zenform.transport.zenoh_bus import free_tcp_port

    raw = small_raw(n=5, duration=20.0, dt=0.01, v_max=2.0)
    sc_path = tmp_path / "sc.toml"
    sc_path.write_bytes(tomli_w.dumps(raw).encode())
    port = free_tcp_port()
    ns = "zenform/query-flood"
    out = tmp_path / "out"
    args = [str(sc_path), "--out", str(out), "--namespace", ns, "--run-mode", "lockstep"]
    args += ["--listen", f"tcp/127.0.0.1:{port}", "--no-rerun", "--no-report", "--quiet"]
    proc = launch_run(args)
    flooder = subprocess.Popen(
        [sys.executable, "-c", FLOODER, f"tcp/127.0.0.1:{port}", ns, "3"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        try:
            said, _ = flooder.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            os.killpg(flooder.pid, signal.SIGKILL)
            said, _ = flooder.communicate(timeout=10)
            pytest.fail(f"the flooder did not finish: {said.decode()[-2000:]}")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(flooder.pid, signal.SIGKILL)
        rc, text = finish_run(proc, timeout=240)
    assert rc == 0, text[-3000:]
    flood = json.loads(said.decode().strip().splitlines()[-1])
    assert flood["gets"] > 3000, flood  # a flood: the old code's session closed at ~11,000
    assert flood["claim"] == ["full"], flood  # worldsim answers still, and every slot is taken
    kinds = [json.loads(line)["kind"] for line in (out / "events.jsonl").read_text().splitlines()]
    assert "agent_lost" not in kinds and "leader_lost" not in kinds, kinds
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] and metrics["step_timeouts"] == 0, metrics
    assert "Unable to push" not in (out / "logs" / "worldsim.log").read_text()


# --- two agents for one robot --------------------------------------------------------


def test_a_second_agent_for_one_robot_is_named_not_silently_mixed_in(tmp_path):
    """A user who starts an outside agent for a robot the run starts too: both
    command its base. In lockstep an agent answers each step once, so a second
    command of the step held is dropped (`duplicate`), the event recorded once,
    and the run is not called deterministic."""
    seen: dict[str, int] = {}

    def second_agent(now, world, agents, leader, evil):
        if world.step > seen.get("step", -1) and world.phase == "running":
            seen["step"] = world.step
            t = world.step * world.sc.dt
            cmd = Command(robot=1, step=world.step, t=t, v=0.3, w=0.0, t_sense_wall=0.0)
            evil.publish(KEYS.cmd(1), encode(cmd))

    world, _, _ = _lockstep(_scenario(), tmp_path, second_agent)
    assert world.duplicated == {1}
    assert world.drops.snapshot().get("duplicate", 0) > 10
    dup = [e for e in _events(tmp_path) if e["kind"] == "duplicate_commands"]
    assert len(dup) == 1 and dup[0]["robot"] == 1
    assert world.metrics["deterministic"] is False
    assert world.metrics["duplicated_robots"] == [1]


def test_an_undisturbed_lockstep_run_has_no_duplicate(tmp_path):
    world, _, _ = _lockstep(_scenario(), tmp_path)
    assert world.duplicated == set() and "duplicate" not in world.drops.snapshot()
    assert world.metrics["deterministic"] is True


def test_the_networks_own_duplicates_are_no_second_agent(tmp_path):
    """`[network] duplicate` delivers a command twice, byte for byte, on purpose:
    the same message again is nothing new, and lockstep stays deterministic."""
    raw = small_raw(n=3, duration=1.0)
    raw["network"] = {"kinds": {"command": {"duplicate": 0.5}}}
    world = run_inproc(parse_scenario(raw), RunSettings(mode="lockstep"), tmp_path)
    assert world.duplicated == set() and "duplicate" not in world.drops.snapshot()
    assert world.metrics["deterministic"] is True


def test_drops_are_named_in_the_nodes_logs(tmp_path, caplog):
    """Where a user reads a run of processes (logs/): worldsim's end-of-run line
    and each agent's own, reasons named (issue 11 item 10)."""

    def junk(now, world, agents, leader, evil):
        if world.phase == "running" and world.step % 10 == 0:
            evil.publish(KEYS.pose(0), b"\xc1 not msgpack")
            evil.publish(KEYS.cmd(1), encode(Pose(robot=1, step=0, t=0.0, x=0.0, y=0.0, theta=0.0)))

    with caplog.at_level(logging.INFO, logger="zenform"):
        _lockstep(_scenario(), tmp_path, junk)
    lines = [r.getMessage() for r in caplog.records]
    ws = [m for m in lines if m.startswith("dropped messages: ")]
    assert len(ws) == 1 and "kind: " in ws[0] and "malformed 1" in ws[0], ws
    own = [m for m in lines if m.startswith("robot 2 dropped")]
    assert len(own) == 1 and "malformed" in own[0], lines
