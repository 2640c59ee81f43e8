"""agent, worldsim and leader driven synchronously over the in-memory bus."""

import json

import numpy as np
import pytest

from tests.conftest import small_raw
from zenform.config.errors import ScenarioError
from zenform.config.scenario import parse_scenario
from zenform.config.settings import RunSettings
from zenform.law.simulate import Trajectory, simulate
from zenform.nodes.agent import AgentNode
from zenform.nodes.inproc import run_inproc
from zenform.nodes.world import WorldNode
from zenform.outputs.recording import load_record, read_events
from zenform.transport.memory import InMemoryBus
from zenform.transport.wire import Control, Keys, Obstacles, Pose, encode, future_window


def test_lockstep_equals_the_reference_simulator(tmp_path):
    sc = parse_scenario(small_raw(n=5, duration=8.0, obstacles=[[-2.0, 0.0], [-4.0, 2.0]]))
    ref = simulate(sc)
    world = run_inproc(sc, RunSettings(mode="lockstep"), tmp_path)
    tr, bad = load_record(tmp_path)
    assert bad == 0 and tr.t.shape == ref.t.shape
    assert ref.frozen.any()  # the APF and the freeze clock were exercised
    for f in Trajectory.FIELDS:
        assert np.allclose(getattr(tr, f), getattr(ref, f), atol=1e-9, rtol=0), f
    assert world.step_timeouts == 0 and world.drops.total == 0
    assert (tmp_path / "metrics.json").exists() and (tmp_path / "latency.json").exists()


def test_realtime_converges_without_collisions(tmp_path):
    raw = small_raw(n=4, duration=60.0, dt=0.02, obstacles=[[-2.0, 0.0]])
    # every agent hears every robot, each on its own timer: the ages follow the schedule
    raw["runtime"] = {"interest": False, "trigger": "timer"}
    sc = parse_scenario(raw)
    world = run_inproc(sc, RunSettings(mode="realtime", speed=1.0), tmp_path)
    m = world.metrics
    assert m["collisions"] == 0 and m["settled"] and m["final_max_position_error"] < 0.1
    lat = json.loads((tmp_path / "latency.json").read_text())
    assert all(a["summary_received"] for a in lat["agents"].values())
    # the phase-shifted schedule decides it: agent 0 hears robot j's pose of the
    # period before, (1 - spread·j/N) of a 20 ms period old; the median is j = 2
    s = RunSettings()
    expected = (1 - s.agent_spread * 2 / 4) * 20.0
    assert lat["agents"]["0"]["pose_age_ms"]["p50"] == pytest.approx(expected, rel=0.02)


@pytest.mark.parametrize(
    ("mode", "network", "deferred"),
    [("realtime", None, True), ("lockstep", None, False), ("realtime", {"delay": 0.05}, True)],
)
def test_agent_reads_its_inputs_at_its_ticks_in_realtime(mode, network, deferred):
    raw = small_raw(n=3, duration=5.0)
    # the plain pose key (interest: test_interest.py), on its own timer: deferred inputs
    raw["runtime"] = {"interest": False, "trigger": "timer"}
    if network:
        raw["network"] = network
    sc = parse_scenario(raw)
    hub = InMemoryBus.create_hub()
    world, bus = hub.client(), hub.client()
    k = Keys("zenform/defer")
    obstacles = encode(Obstacles(step=0, t=0.0, obstacles=((5.0, 5.0, 0.3, 1.2),)))
    world.queryable(k.obstacles(), lambda key, req: obstacles)
    agent = AgentNode(bus, k, sc, 1, RunSettings())
    clock = [0.0]
    agent.inbox.clock = lambda: clock[0]  # arrivals on the test's clock
    assert agent.start()
    start = Control(command="start", params={**RunSettings(mode=mode).to_params(), "wall0": 0.0})
    world.publish(k.control(), encode(start))
    agent.poll(0.0)
    pose = Pose(robot=0, step=1, t=0.01, x=1.0, y=2.0, theta=0.0, t_wall=0.01)
    clock[0] = 0.01
    world.publish(k.pose(0), encode(pose))
    # deferred: waiting in the bus until the agent's next poll, not in its inbox
    assert len(agent.inbox) == (0 if deferred else 1)
    agent.poll(0.02)
    if network:  # held by the injected delay, counted from the tick that took it in
        assert 0 not in agent.neighbours
        clock[0] = 0.06
        agent.poll(0.06)  # 0.02 + 0.05 is more than half a period on
        assert 0 not in agent.neighbours
        clock[0] = 0.066
        agent.poll(0.066)  # within half a period: released at this tick
        assert agent.neighbours[0].msg.x == 1.0
    assert agent.neighbours[0].msg.x == 1.0


def test_watchdog_stops_a_robot_whose_agent_died_and_the_others_avoid_it(tmp_path):
    sc = parse_scenario(small_raw(n=4, duration=20.0, dt=0.02))
    killed = {}

    def kill_agent_1(now, world, agents, leader):
        if not killed and world.step * sc.dt >= 5.0:
            agents[1].stopped = True  # no more commands...
            agents[1].close()  # ...and its liveliness token is gone
            killed["t"] = world.step * sc.dt

    world = run_inproc(sc, RunSettings(mode="realtime", watchdog=0.2), tmp_path, hook=kill_agent_1)
    tr, _ = load_record(tmp_path)
    after = tr.t > killed["t"] + 0.3
    assert np.all(tr.v[after, 1] == 0.0) and np.all(tr.w[after, 1] == 0.0)
    assert np.ptp(tr.pose[after, 1, 0]) == 0.0  # it stands still
    kinds = [e["kind"] for e in read_events(tmp_path)]
    assert "watchdog_stop" in kinds and "agent_lost" in kinds
    assert world.watchdog_stops >= 1


def test_silent_neighbour_stays_an_obstacle():
    hub = InMemoryBus.create_hub()
    sc = parse_scenario(small_raw(n=2))
    keys = Keys("zenform/t")
    a = AgentNode(hub.client(), keys, sc, 0, RunSettings())
    a.obstacles = np.zeros((0, 4))
    assert a.start()
    other = hub.client()
    other.publish(keys.pose(1), encode(Pose(robot=1, step=3, t=0.03, x=1.0, y=2.0, theta=0.0)))
    token = other.liveliness_token(keys.alive(1))
    a.poll(0.0)
    token.close()  # neighbour 1's agent is gone
    a.poll(0.1)
    assert 1 in a.dead and a.neighbours[1].msg.x == 1.0  # noted, not forgotten


def test_inputs_arriving_together_are_judged_against_the_newest_odometry():
    # Before the start (and in lockstep) an agent's current step is its newest
    # odometry's. Inputs taken in at one poll share their arrival time: a pose
    # arriving with an odometry that moved the step on is judged against the new
    # step, not the one before it (a per-arrival cache must not keep the old).
    hub = InMemoryBus.create_hub()
    sc = parse_scenario(small_raw(n=2))
    keys = Keys("zenform/together")
    a = AgentNode(hub.client(), keys, sc, 0, RunSettings())
    a.obstacles = np.zeros((0, 4))
    a.inbox.clock = lambda: 5.0  # every arrival at the same instant
    assert a.start()
    window = future_window(sc.dt)
    world = hub.client()
    odom_step, pose_step = window - 1, 2 * window - 2  # the pose: ahead of 0 by > window
    world.publish(
        keys.odom(0), encode(Pose(robot=0, step=odom_step, t=0.0, x=0.0, y=0.0, theta=0.0))
    )
    world.publish(
        keys.pose(1), encode(Pose(robot=1, step=pose_step, t=0.0, x=1.0, y=2.0, theta=0.0))
    )
    a.poll(5.0)
    assert a.arrived_odom == odom_step
    assert 1 in a.neighbours and a.neighbours[1].msg.step == pose_step
    assert a.drops.total == 0


def test_malformed_messages_are_dropped_and_counted(tmp_path):
    raw = small_raw(n=3, duration=3.0)
    raw["runtime"] = {"interest": False}  # agent 0 keeps robot 2 as a body, however far
    sc = parse_scenario(raw)
    keys = Keys("zenform/inproc")
    seen = {}

    def inject(now, world, agents, leader):
        if not seen:
            seen["agents"] = agents
            bus = agents[0].bus
            for key in (keys.cmd(1), keys.pose(2), keys.leader(), keys.telemetry(0), keys.odom(0)):
                bus.publish(key, b"\x93garbage")
            # a pose claiming to be robot 2, published on robot 1's key
            bus.publish(keys.pose(1), encode(Pose(robot=2, step=0, t=0.0, x=9.0, y=9.0, theta=0.0)))

    world = run_inproc(sc, RunSettings(mode="lockstep"), tmp_path, hook=inject)
    assert world.done and world.step == sc.n_steps
    assert world.drops.total == 3  # the cmd, telemetry and leader garbage
    a0 = seen["agents"][0]
    # agent 0: garbage odom, pose(2), leader, and the id/key mismatch on pose(1)
    assert a0.drops.total == 4 and a0.drops["id_mismatch"] == 1
    assert a0.neighbours[2].msg.x != 9.0
    tr, _ = load_record(tmp_path)
    assert np.isfinite(tr.pose).all()


def test_other_namespace_is_invisible():
    hub = InMemoryBus.create_hub()
    sc = parse_scenario(small_raw(n=2))
    a = AgentNode(hub.client(), Keys("zenform/run-a"), sc, 0, RunSettings())
    a.obstacles = np.zeros((0, 4))
    a.start()
    stranger = hub.client()
    kb = Keys("zenform/run-b")
    stranger.publish(kb.pose(1), encode(Pose(robot=1, step=0, t=0.0, x=0.0, y=0.0, theta=0.0)))
    stranger.publish(kb.odom(0), encode(Pose(robot=0, step=0, t=0.0, x=0.0, y=0.0, theta=0.0)))
    a.poll(0.0)
    assert a.neighbours == {} and a.odom is None


def _impaired(net: dict, **kw) -> "parse_scenario":
    raw = small_raw(n=4, duration=kw.pop("duration", 8.0), obstacles=[[-2.0, 0.0]])
    raw["network"] = net
    raw.update(kw)
    return parse_scenario(raw)


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_injected_delay_shows_in_the_measured_pose_ages(tmp_path, mode):
    sc = _impaired({"kinds": {"neighbour_pose": {"delay": 0.1}}})
    run_inproc(sc, RunSettings(mode=mode), tmp_path)
    ages = json.loads((tmp_path / "latency.json").read_text())["agents"]["1"]
    key = "pose_age_sim_ms" if mode == "lockstep" else "pose_age_ms"
    # 100 ms of delay, plus at most one control period (10 ms) of sampling
    assert 100.0 <= ages[key]["p50"] <= 111.0, ages


def test_impaired_lockstep_is_deterministic_and_loss_is_real(tmp_path):
    sc = _impaired({"delay": 0.03, "jitter": 0.02, "loss": 0.3, "duplicate": 0.1})
    a = run_inproc(sc, RunSettings(mode="lockstep"), tmp_path / "a")
    b = run_inproc(sc, RunSettings(mode="lockstep"), tmp_path / "b")
    ta, _ = load_record(tmp_path / "a")
    tb, _ = load_record(tmp_path / "b")
    assert np.array_equal(ta.pose, tb.pose) and np.array_equal(ta.v, tb.v)
    ref = simulate(sc)
    assert not np.allclose(ta.pose, ref.pose)  # the impairment changed the run
    assert a.step_timeouts == 0 and b.net.lost == a.net.lost > 0


def test_agent_clock_offset_shifts_the_excitation(tmp_path):
    # φ(t) is a 4 s pulse, on 80 %: a 2 s offset moves robot 0's pulse edges
    sc = _impaired({}, runtime={"agents": {"0": {"clock_offset": 2.0}}})
    run_inproc(sc, RunSettings(mode="lockstep"), tmp_path)
    tr, _ = load_record(tmp_path)
    ref = simulate(sc)
    assert not np.allclose(tr.w[:, 0], ref.w[:, 0])  # robot 0 runs on its own clock
    assert np.allclose(tr.w[:50, 1], ref.w[:50, 1])  # the others did not move, at first


def test_without_a_leader_agents_hold_their_reference(tmp_path):
    sc = parse_scenario(small_raw(n=3, duration=12.0, dt=0.02))
    gone = {}

    def kill_leader(now, world, agents, leader):
        if not gone and world.step * sc.dt >= 4.0:
            leader.close()  # liveliness gone, no more states
            leader.stopped = True
            gone["k"] = world.step

    run_inproc(sc, RunSettings(mode="realtime"), tmp_path, hook=kill_leader)
    tr, _ = load_record(tmp_path)
    k = gone["k"] + 20
    assert tr.frozen[k:].all()  # held, as frozen
    held = tr.desired[k:, :, :2]
    assert np.allclose(held, held[0], atol=1e-9)  # and the reference does not move


def test_slot_claims_never_share_a_slot_and_free_slots_return(tmp_path):
    from zenform.nodes.agent import claim_slot

    hub = InMemoryBus.create_hub()
    sc = parse_scenario(small_raw(n=3))
    keys = Keys("zenform/slots")
    world = WorldNode(hub.client(), keys, sc, RunSettings(), tmp_path)
    world.start(0.0)
    got = [claim_slot(hub.client(), keys, timeout=1) for _ in range(3)]
    assert sorted(got) == [0, 1, 2]
    with pytest.raises(RuntimeError, match="taken"):
        claim_slot(hub.client(), keys, timeout=1)
    # agent 1 comes alive, then dies: its slot can be claimed again
    token = hub.client().liveliness_token(keys.alive(1))
    world.poll(1.0)
    for r in list(world._reserved):
        if r != 1:
            world._reserved[r] = (world._reserved[r][0], 0.0)  # let the others lapse
    token.close()
    world.poll(2.0)
    again = {claim_slot(hub.client(), keys, timeout=1) for _ in range(3)}
    assert again == {0, 1, 2}
    world.close()


@pytest.mark.parametrize(("trigger", "gather"), [("odom", 0.0), ("odom", 0.3), ("timer", 0.0)])
def test_odometry_trigger_acts_on_arrival_the_timer_on_its_phase(tmp_path, trigger, gather):
    """In memory every node ticks exactly on its schedule, so sense→act is the
    schedule's own delay: odometry-triggered, the agent acts on the odometry at
    once (gather 0, the default) or once the step's leader state is in too (the
    leader's phase, 0.05 of a period); on its own timer, at its phase offset
    (0.15 + 0.5·i/N of a period)."""
    raw = small_raw(n=4, duration=10.0, dt=0.02, obstacles=[[-2.0, 0.0]])
    raw["runtime"] = {"trigger": trigger}
    sc = parse_scenario(raw)
    world = run_inproc(sc, RunSettings(mode="realtime", speed=1.0, gather=gather), tmp_path)
    assert world.done and world.metrics["collisions"] == 0
    lat = json.loads((tmp_path / "latency.json").read_text())
    s = RunSettings()
    for i, a in lat["agents"].items():
        if trigger == "odom":
            phase = s.leader_phase if gather > 0 else 0.0
        else:
            phase = s.agent_phase + s.agent_spread * int(i) / 4
        want = phase * 20
        assert a["sense_act_ms"]["p50"] == pytest.approx(want, abs=0.05), (i, a["sense_act_ms"])
        assert a["missed_deadlines"] == 0 and a["computes"] >= 490  # one per 20 ms for 10 s


def test_an_unknown_trigger_is_named():
    raw = small_raw()
    raw["runtime"] = {"trigger": "sometimes"}
    with pytest.raises(ScenarioError, match=r'runtime.trigger = "sometimes": expected one of'):
        parse_scenario(raw)
