"""Dead reckoning and send-on-delta ([agent]; zenform/law/reckoning.py, docs/reckoning.md)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.conftest import general_step_only, small_raw
from zenform.config.errors import ScenarioError
from zenform.config.scenario import parse_scenario
from zenform.config.settings import RunSettings
from zenform.law.kinematics import V_BOUND, integrate_unicycle
from zenform.law.reckoning import (
    UNHEARD,
    LawPredictor,
    ReferenceSensing,
    Sample,
    arc,
    arc_pose,
    estimate,
    near,
    own_pose,
    should_send,
    usable,
)
from zenform.law.simulate import Trajectory, law_model, reference_sensing, simulate
from zenform.nodes.agent import AgentNode
from zenform.nodes.inproc import run_inproc
from zenform.outputs.recording import load_record
from zenform.transport.memory import InMemoryBus
from zenform.transport.wire import (
    Command,
    Control,
    Keys,
    LeaderState,
    Obstacles,
    Pose,
    decode,
    encode,
)

finite = st.floats(-10.0, 10.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(
    x=finite,
    y=finite,
    th=st.floats(-3.1, 3.1),
    v=finite,
    w=st.floats(-5.0, 5.0),
    tau=st.floats(0.0, 2.0),
)
def test_extrapolation_is_the_exact_arc(x, y, th, v, w, tau):
    # the exact arc, against the unicycle integrated in a thousand small steps
    ex, ey = arc(x, y, th, v, w, tau)
    pose = np.array([x, y, th])
    for _ in range(1000):
        pose = integrate_unicycle(pose, v, w, tau / 1000)
    # near the straight-line switch (|ω·τ| just above 1e-9) the closed form keeps
    # ~1e-16/|ω·τ| of relative precision: 1e-7 of the distance driven
    assert math.hypot(ex - pose[0], ey - pose[1]) < 2e-7 * (1 + abs(v) * tau)


def test_a_neighbour_that_turns_is_followed_round_its_circle():
    # v = 1 m/s, ω = 1 rad/s: a circle of radius 1 about (0, 1), a quarter in π/2 s
    s = Sample(0.0, 0.0, 0.0, t=10.0, v=1.0, w=1.0)
    x, y = estimate(s, 10.0 + math.pi / 2, True, heartbeat=5.0)
    assert (x, y) == pytest.approx((1.0, 1.0), abs=1e-12)
    x, y = estimate(s, 10.0 + math.pi, True, heartbeat=5.0)
    assert (x, y) == pytest.approx((0.0, 2.0), abs=1e-12)
    # without prediction it stays where it was heard
    assert estimate(s, 10.0 + math.pi, False, heartbeat=5.0) == (0.0, 0.0)


def test_the_own_pose_is_carried_along_the_commands_the_base_held():
    # odometry taken at t = 1.0 s; the base held (1, 0) from 0.9 s, (2, 0.5) from
    # 1.004 s and (0, 1) from 1.012 s: the pose at 1.015 s is those three arcs,
    # as worldsim's integrator drives them
    held = [(0.5, 9.0, 9.0), (0.9, 1.0, 0.0), (1.004, 2.0, 0.5), (1.012, 0.0, 1.0)]
    x, y, th = own_pose(0.5, -1.0, 0.3, 1.0, held, 1.015)
    pose = np.array([0.5, -1.0, 0.3])
    for v, w, tau in [(1.0, 0.0, 0.004), (2.0, 0.5, 0.008), (0.0, 1.0, 0.003)]:
        pose = integrate_unicycle(pose, v, w, tau)
    assert (x, y, th) == pytest.approx(tuple(pose), abs=1e-12)
    # nothing held yet: the base stands; no time to cover: the pose as heard
    assert own_pose(0.5, -1.0, 0.3, 1.0, [], 1.2) == (0.5, -1.0, 0.3)
    assert own_pose(0.5, -1.0, 0.3, 1.0, held, 1.0) == (0.5, -1.0, 0.3)
    # a command that takes over only after `until` does not move it
    x, y, _ = own_pose(0.0, 0.0, 0.0, 1.0, [(1.0, 1.0, 0.0), (1.1, 5.0, 0.0)], 1.05)
    assert (x, y) == pytest.approx((0.05, 0.0), abs=1e-12)


def test_an_estimate_never_runs_past_one_heartbeat():
    # a neighbour that stopped speaking (or stopped moving and has not said so
    # yet) is held where one heartbeat took it, however late it is now
    s = Sample(0.0, 0.0, 0.0, t=0.0, v=2.0, w=0.0)
    assert estimate(s, 0.25, True, heartbeat=0.5) == pytest.approx((0.5, 0.0))
    assert estimate(s, 0.5, True, heartbeat=0.5) == pytest.approx((1.0, 0.0))
    assert estimate(s, 60.0, True, heartbeat=0.5) == pytest.approx((1.0, 0.0))
    # a pose stamped after "now" (a clock behind) is not run backwards
    assert estimate(s, -1.0, True, heartbeat=0.5) == (0.0, 0.0)


def test_send_on_delta_sends_when_the_estimate_is_off_and_on_the_heartbeat():
    last = Sample(0.0, 0.0, 0.0, t=0.0, v=1.0, w=0.0)
    kw = {"delta": 0.02, "heartbeat": 1.0}
    assert should_send(None, 5.0, 5.0, 0.0, predict=True, **kw)  # the first pose
    # moving as predicted: nothing to say until the heartbeat
    assert not should_send(last, 0.5, 0.0, 0.5, predict=True, **kw)
    assert should_send(last, 1.0, 0.0, 1.0, predict=True, **kw)
    # stopped at 0.3 m: the receivers' estimate drifts off by > 2 cm at t = 0.33 s
    assert not should_send(last, 0.3, 0.0, 0.31, predict=True, **kw)
    assert should_send(last, 0.3, 0.0, 0.33, predict=True, **kw)
    # receivers that do not predict hold the last pose: any 2 cm of motion is news
    assert should_send(last, 0.03, 0.0, 0.03, predict=False, **kw)
    assert not should_send(last, 0.01, 0.0, 0.01, predict=False, **kw)
    # publish_delta = 0: every tick, the paper's law
    assert should_send(last, 0.5, 0.0, 0.5, delta=0.0, heartbeat=1.0, predict=True)


def test_which_poses_a_lockstep_step_may_use():
    assert usable(10, 10, 0, on_delta=False)  # the step's own, waited for
    assert not usable(10, 10, 0, on_delta=True)  # maybe in, maybe not: never used
    assert usable(9, 10, 0, on_delta=True)
    assert usable(5, 10, 5, on_delta=True) and not usable(6, 10, 5, on_delta=False)


def _raw(agent: dict, delay: float = 0.0, duration: float = 8.0) -> dict:
    raw = small_raw(n=5, duration=duration, obstacles=[[-2.0, 0.0], [-4.0, 2.0]])
    if delay:
        raw["network"] = {"kinds": {"neighbour_pose": {"delay": delay}}}
    raw["agent"] = agent
    return raw


CASES = {
    "delay, no prediction": ({}, 0.05),
    "delay, dead reckoning": ({"predict": "dead_reckoning"}, 0.05),
    "send-on-delta, dead reckoning": ({"predict": "dead_reckoning", "publish_delta": 0.02}, 0.0),
    "send-on-delta, held poses": ({"publish_delta": 0.02}, 0.0),
    "send-on-delta near neighbours, dead reckoning": (
        {"predict": "dead_reckoning", "publish_delta": 0.02, "publish_near": True},
        0.0,
    ),
    "delay, the law run forward": ({"predict": "law"}, 0.05),
    "both, delay, short heartbeat": (
        {"predict": "dead_reckoning", "publish_delta": 0.02, "heartbeat": 0.5},
        0.1,
    ),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_distributed_lockstep_equals_the_reference_with_the_options_on(tmp_path, name):
    agent, delay = CASES[name]
    sc = parse_scenario(_raw(agent, delay))
    sensing, notes = reference_sensing(sc)
    assert sensing is not None and notes == []
    ref = simulate(sc, sensing=sensing)
    world = run_inproc(sc, RunSettings(mode="lockstep"), tmp_path)
    tr, bad = load_record(tmp_path)
    assert bad == 0 and world.step_timeouts == 0
    for f in Trajectory.FIELDS:
        assert np.allclose(getattr(tr, f), getattr(ref, f), atol=1e-9, rtol=0), f
    paper = simulate(parse_scenario(_raw({})))
    if sc.agent.law:
        # the law run forward undoes the delay: the paper's undelayed run, while
        # the same delay without it is another run
        assert np.allclose(ref.pose, paper.pose, atol=1e-9, rtol=0)
        late = parse_scenario(_raw({}, delay))
        assert not np.allclose(simulate(late, sensing=reference_sensing(late)[0]).pose, paper.pose)
    else:  # the options changed the run: it is not the paper's
        assert not np.allclose(ref.pose, paper.pose, atol=1e-6)
    # the agents sent what the reference says they would
    lat = json.loads((tmp_path / "latency.json").read_text())
    sent = [lat["agents"][str(i)]["poses_sent"] for i in range(sc.n_robots)]
    assert sent == [len(s) for s in sensing.sent_steps]
    rates = [lat["agents"][str(i)]["poses_per_s"] for i in range(sc.n_robots)]
    assert rates == pytest.approx([n / (sc.n_steps * sc.dt) for n in sent], rel=0.01)
    if sc.agent.on_delta:
        assert sum(sent) < 0.5 * sc.n_robots * sc.n_steps
        assert lat["lost_total"] == 0  # skipped steps are not losses


def test_near_is_apf_range_plus_delta_plus_a_step_of_both_speeds():
    # reach 1.2 + delta 0.02 + (1 + 3) m/s x 0.01 s = 1.26 m
    kw = {"reach": 1.2, "delta": 0.02, "dt": 0.01}
    assert near(0.0, 0.0, 1.0, [(1.259, 0.0, -3.0)], **kw)
    assert not near(0.0, 0.0, 1.0, [(1.261, 0.0, -3.0)], **kw)
    assert not near(0.0, 0.0, 1.0, [(0.0, 1.25, 0.0)], **kw)  # 1.23 m with a still neighbour
    assert near(0.0, 0.0, 1.0, [(9.0, 9.0, 0.0), (0.3, -1.1, 0.0)], **kw)
    assert not near(0.0, 0.0, 1.0, [], **kw)


def test_publishing_near_neighbours_sends_every_step_only_while_they_are_near():
    def run(publish_near: bool) -> list[list[int]]:
        hear = ReferenceSensing(
            2, 0.01, 0, predict=True, publish_delta=0.02, heartbeat=1.0,
            publish_near=publish_near, reach=1.2,
        )  # fmt: skip
        for k in range(40):  # two still robots 1 m apart, then robot 1 jumps 4 m away
            x1 = 1.0 if k < 20 else 5.0
            hear.publish(k, np.array([[0.0, 0.0, 0.0], [x1, 0.0, 0.0]]))
            hear.drove(np.zeros(2), np.zeros(2))
        return hear.sent_steps

    assert run(False) == [[0], [0, 20]]  # still: the first pose, then the jump
    near_0, near_1 = run(True)
    # each hears the other from step 1 (poses sent before the step) until robot 1's
    # pose from 5 m is heard at step 21
    assert near_0 == list(range(21)) and near_1 == list(range(21))


def test_lockstep_with_both_options_is_deterministic(tmp_path):
    sc = parse_scenario(_raw({"predict": "dead_reckoning", "publish_delta": 0.02}, 0.05))
    run_inproc(sc, RunSettings(mode="lockstep"), tmp_path / "a")
    run_inproc(sc, RunSettings(mode="lockstep"), tmp_path / "b")
    a, _ = load_record(tmp_path / "a")
    b, _ = load_record(tmp_path / "b")
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.v, b.v)


def test_the_reference_hears_nobody_before_the_delay_has_passed():
    sc = parse_scenario(_raw({}, delay=0.05))
    sensing, _ = reference_sensing(sc)
    assert sensing is not None and sensing.delay == 5
    pose = np.array(sc.poses)
    for k in range(5):
        sensing.publish(k, pose + k)
        assert (sensing.bodies(k) == UNHEARD).all()
        sensing.drove(np.zeros(5), np.zeros(5))
    sensing.publish(5, pose + 5)
    assert np.array_equal(sensing.bodies(5), pose[:, :2])  # step 0's poses, 5 steps on


def test_a_dead_reckoned_neighbour_that_goes_silent_is_held_after_one_heartbeat():
    sc = parse_scenario(_raw({"predict": "dead_reckoning", "heartbeat": 0.2}))
    sensing, _ = reference_sensing(sc)
    assert sensing is not None
    pose = np.zeros((5, 3))
    sensing.drove(np.full(5, 1.0), np.zeros(5))
    sensing.publish(0, pose)
    sensing._sent = [s[:1] for s in sensing._sent]  # nobody speaks again
    at = [sensing.bodies(k)[0, 0] for k in (10, 20, 100, 1000)]
    assert at == pytest.approx([0.1, 0.2, 0.2, 0.2])


def test_what_the_reference_cannot_model_is_said():
    raw = _raw({"predict": "dead_reckoning"})
    raw["network"] = {
        "kinds": {"neighbour_pose": {"delay": 0.1, "jitter": 0.01}, "leader": {"delay": 0.1}}
    }
    _, notes = reference_sensing(parse_scenario(raw))
    assert any("jitter" in n for n in notes) and any("leader" in n for n in notes)
    assert reference_sensing(parse_scenario(_raw({})))[0] is None  # the paper's hearing
    # the scripted faults are zenform run's to carry out: said, not silently dropped
    raw = _raw({})
    raw["faults"] = [{"kind": "kill_agent", "robot": 1, "at": 0.5}]
    sensing, notes = reference_sensing(parse_scenario(raw))
    assert sensing is None and notes == [
        "[[faults]] (kill_agent) are not modelled: zenform run carries them out"
    ]


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("predict", "kalman", 'one of "none", "dead_reckoning"'),
        ("publish_delta", -1, "a distance >= 0"),
        ("heartbeat", 0, "a period > 0"),
        ("publish_delta", "far", "a finite number"),
        ("publish_near", "yes", "true or false"),
        ("predict_own", 1, "true or false"),
    ],
)
def test_a_bad_agent_option_is_named_with_its_value(key, value, expected):
    with pytest.raises(ScenarioError) as e:
        parse_scenario(_raw({key: value}))
    assert f"agent.{key}" in str(e.value) and expected in str(e.value)
    assert repr(value) in str(e.value) or str(value) in str(e.value)


def test_the_reference_bounds_commands_as_worldsim_does(tmp_path):
    # a position gain of 100/s asks for hundreds of m/s; the bases apply at most
    # kinematics.V_BOUND, in the reference as in worldsim, which then agree
    sc = parse_scenario(small_raw(n=3, duration=0.5, c2=100.0))
    ref = simulate(sc)
    assert np.abs(ref.v).max() == V_BOUND
    run_inproc(sc, RunSettings(mode="lockstep"), tmp_path)
    tr, _ = load_record(tmp_path)
    for f in Trajectory.FIELDS:
        assert np.allclose(getattr(tr, f), getattr(ref, f), atol=1e-9, rtol=0), f


def test_law_prediction_needs_every_pose_and_says_so():
    with pytest.raises(ScenarioError) as e:
        parse_scenario(_raw({"predict": "law", "publish_delta": 0.02}))
    assert "agent.publish_delta = 0.02" in str(e.value) and 'predict = "law"' in str(e.value)


def _copy(sc, steps: int, hear=None) -> LawPredictor:
    """A LawPredictor started at the scenario's poses, stepped to `steps`, told
    what `hear` says there, then stepped 3 more."""
    law = LawPredictor(law_model(sc), 10)
    law.start(0, np.array(sc.poses, dtype=np.float64), np.ones(sc.n_robots, dtype=bool))
    law.advance(steps)
    if hear is not None:
        hear(law)
    law.advance(steps + 3)
    return law


def test_the_copy_moves_a_robot_by_how_far_it_was_heard_from_it():
    sc = parse_scenario(_raw({"predict": "law"}, delay=0.05))
    free = _copy(sc, 5)
    # heard where the copy had it: nothing changes
    same = _copy(sc, 5, lambda law: law.heard_all([(4, 3, *law.at(3)[4])]))
    assert same.corrections == 0 and np.array_equal(same.now(), free.now())
    # heard 0.1 m east of where the copy had it at step 3: its rows from step 3
    # on move by that before the copy steps on
    seen = {}

    def off(law: LawPredictor) -> None:
        x, y, th = law.at(3)[4]
        law.heard_all([(4, 3, x + 0.1, y, th)])
        seen.update(at3=law.at(3)[4], at5=law.at(5)[4])

    moved = _copy(sc, 5, off)
    assert moved.corrections == 1
    assert seen["at3"] == pytest.approx(free.at(3)[4] + (0.1, 0, 0), abs=1e-12)
    assert seen["at5"] == pytest.approx(free.at(5)[4] + (0.1, 0, 0), abs=1e-12)
    assert not np.allclose(moved.now()[4], free.now()[4])
    # the same pose again is not taken twice, nor one older than the last taken
    moved.heard_all([(4, 3, 0.0, 0.0, 0.0)])
    assert moved.corrections == 1


def test_the_copy_holds_a_silent_robot_and_places_one_heard_for_the_first_time():
    sc = parse_scenario(_raw({"predict": "law"}, delay=0.05))
    free = _copy(sc, 5)
    held = _copy(sc, 5, lambda law: law.hold(3, 1.0, 2.0, 0.5))
    assert tuple(held.now()[3]) == (1.0, 2.0, 0.5) and not held.moving[3]
    assert not np.allclose(free.now()[3], (1.0, 2.0, 0.5))
    law = LawPredictor(law_model(sc), 10)
    start = np.array(sc.poses, dtype=np.float64)
    start[2] = UNHEARD
    law.start(0, start, np.arange(5) != 2)
    law.advance(4)
    assert (law.now()[2, :2] == UNHEARD).all()  # not heard from: beyond every range
    law.heard_all([(2, 2, -1.0, -1.0, 0.0)])  # placed there, and moved on by the law
    assert tuple(law.at(2)[2]) == (-1.0, -1.0, 0.0) and law.moving[2]
    assert law.corrections == 0
    assert not np.allclose(law.advance(6)[2, :2], (-1.0, -1.0), atol=1e-6)


def test_a_pose_of_a_step_the_copy_has_not_reached_is_taken_when_it_gets_there():
    # realtime: a neighbour's clock a little ahead, or a delay of 0 (the reference
    # hears step k's poses before stepping to k)
    sc = parse_scenario(_raw({"predict": "law"}))
    free = _copy(sc, 5)
    law = LawPredictor(law_model(sc), 10)
    law.start(0, np.array(sc.poses, dtype=np.float64), np.ones(5, dtype=bool))
    law.advance(5)
    law.heard_all([(1, 7, -3.0, 1.0, 0.25)])
    assert law.corrections == 0 and np.array_equal(law.now(), free.at(5))
    law.advance(6)
    assert np.array_equal(law.at(6)[1], free.at(6)[1])  # not yet
    law.advance(8)
    assert law.corrections == 1
    assert law.at(7)[1] == pytest.approx((-3.0, 1.0, 0.25), abs=1e-12)
    assert np.array_equal(law.at(6)[1], free.at(6)[1])  # the past it did not see stays


def test_realtime_agents_that_predict_with_the_law_report_their_copy(tmp_path):
    raw = _raw({"predict": "law"}, delay=0.06, duration=2.0)
    raw["scenario"]["dt"] = 0.02
    world = run_inproc(parse_scenario(raw), RunSettings(mode="realtime"), tmp_path)
    lat = json.loads((tmp_path / "latency.json").read_text())
    for i in range(5):
        law = lat["agents"][str(i)]["law"]
        assert isinstance(law["corrections"], int), (i, law)
        assert world.summaries[i]["law_corrections"] == law["corrections"]
        if law["corrections"]:
            assert 0 < law["correction_rms_m"] <= law["correction_max_m"]
    # the copy is off by what realtime does not model: commands act when they
    # reach worldsim, not at the step of the pose they were computed from
    assert any(lat["agents"][str(i)]["law"]["corrections"] for i in range(5))


def test_the_copys_fast_step_changes_no_bit(monkeypatch):
    """LawPredictor steps with the reference loop's FreeStep and ArcStep where
    it can: against formation_step and integrate_unicycle alone, with poses
    heard off the copy, two robots never heard and one held, the same bits."""
    import zenform.law.reckoning as rk

    sc = parse_scenario(_raw({"predict": "law"}, delay=0.05))
    n = sc.n_robots

    def run() -> np.ndarray:
        rng = np.random.default_rng(1)
        law = LawPredictor(law_model(sc), 102)
        moving = np.ones(n, dtype=bool)
        moving[[1, n - 1]] = False
        law.start(0, np.array(sc.poses, dtype=np.float64), moving)
        out = []
        for k in range(1, 1500):
            if k % 7 == 0 and k > 20:
                at = law.at(k - 11)
                js = [int(j) for j in rng.choice(n, 3, replace=False)]
                law.heard_all((j, k - 11, at[j, 0] + rng.normal(0, 1e-3), *at[j, 1:]) for j in js)
            if k == 700:
                law.hold(2, 1.0, 2.0, 0.0)
            out.append(law.advance(k))
        return np.array(out)

    taken = []

    class Counts(rk.FreeStep):
        def __call__(self, *args):
            taken.append(super().__call__(*args))
            return taken[-1]

    monkeypatch.setattr(rk, "FreeStep", Counts)
    fast = run()
    assert 0 < sum(taken) < len(taken)  # both paths were taken

    general_step_only(monkeypatch, rk)
    general = run()
    assert fast.tobytes() == general.tobytes()


LEADER = (0.2, 0.05)  # the leader's (v, ω) from (0, 0, 0) at t = 0, in the tests below


def _own_agent(predict_own: bool, obstacle: tuple[float, float]):
    """Robot 1 of a 2-robot scenario on the in-memory bus, realtime on its own
    timer from wall0 = 0 (the run's time is the test's clock), with one
    obstacle near enough for the APF to act. Nothing answers the clock query:
    no round trip measured, no lead (a command acts when sent). act() hands it
    an odometry and the leader's state (stamped `leader_at`, else now, on the
    leader's arc), then runs its tick."""
    raw = small_raw(n=2, duration=5.0)
    raw["runtime"] = {"interest": False, "trigger": "timer"}
    raw["agent"] = {"predict_own": predict_own}
    sc = parse_scenario(raw)
    hub = InMemoryBus.create_hub()
    world, bus = hub.client(), hub.client()
    k = Keys("zenform/own")
    obstacles = encode(Obstacles(step=0, t=0.0, obstacles=((*obstacle, 0.3, 1.2),)))
    world.queryable(k.obstacles(), lambda key, req: obstacles)
    sent: list[Command] = []
    world.subscribe(k.cmd(1), lambda key, payload: sent.append(decode(payload, Command)))
    agent = AgentNode(bus, k, sc, 1, RunSettings())
    assert agent.start()
    start = Control(
        command="start", params={**RunSettings(mode="realtime").to_params(), "wall0": 0.0}
    )
    world.publish(k.control(), encode(start))
    agent.poll(0.0)

    def act(
        step: int, pose: tuple[float, float, float], now: float, leader_at: float | None = None
    ) -> Command:
        x, y, th = pose
        world.publish(
            k.odom(1),
            encode(Pose(robot=1, step=step, t=step * sc.dt, x=x, y=y, theta=th, t_wall=now)),
        )
        t_l = now if leader_at is None else leader_at
        lx, ly, lth = arc_pose(0.0, 0.0, 0.0, *LEADER, t_l)
        state = LeaderState(
            step=round(t_l / sc.dt), t=t_l, x=lx, y=ly, theta=lth, v=LEADER[0], w=LEADER[1]
        )
        world.publish(k.leader(), encode(state))
        agent.poll(now)
        agent.tick(now)
        return sent[-1]

    return agent, act


def test_an_agent_predicting_its_own_pose_acts_as_on_the_pose_its_base_has_then():
    # the odometry of step 2 (t = 0.02 s) reaches the agent at 0.035 s; its base
    # has driven the command the agent sent at 0.01 s since: the agent acts as
    # one without the option would on the pose the base has at 0.035 s
    obstacle = (-0.9, 0.5)
    start, later = (-0.2, 1.0, 0.4), (-0.15, 1.02, 0.45)
    own, act_own = _own_agent(True, obstacle)
    plain, act_plain = _own_agent(False, obstacle)
    first = act_own(1, start, 0.01)
    assert act_plain(1, start, 0.01) == first  # no time to cover yet: the same command
    assert first.v != 0.0 and first.w != 0.0
    got = act_own(2, later, 0.035)
    there = integrate_unicycle(np.array(later), first.v, first.w, 0.015)
    want = act_plain(2, tuple(there), 0.035)
    assert (got.v, got.w) == pytest.approx((want.v, want.w), rel=1e-12, abs=1e-12)
    assert abs(got.v - act_plain(2, later, 0.035).v) > 1e-6  # and the pose as heard differs
    assert own._held and not plain._held


def test_predicting_the_own_pose_changes_nothing_in_lockstep(tmp_path):
    # lockstep integrates a step once its commands are in: no lag to carry over,
    # so the run is the reference's (the paper's law) with the option on
    sc = parse_scenario(_raw({"predict_own": True}))
    assert reference_sensing(sc) == (None, [])
    ref = simulate(sc)
    world = run_inproc(sc, RunSettings(mode="lockstep"), tmp_path)
    tr, bad = load_record(tmp_path)
    assert bad == 0 and world.step_timeouts == 0
    for f in Trajectory.FIELDS:
        assert np.allclose(getattr(tr, f), getattr(ref, f), atol=1e-9, rtol=0), f


def test_an_own_pose_older_than_a_heartbeat_is_taken_as_heard():
    # the odometry feed cut: the step-2 odometry is 1.18 s old when it arrives,
    # past the 1 s heartbeat; the agent does not carry it blind along its commands
    obstacle = (-0.9, 0.5)
    start, later = (-0.2, 1.0, 0.4), (-0.15, 1.02, 0.45)
    own, act_own = _own_agent(True, obstacle)
    _, act_plain = _own_agent(False, obstacle)
    assert act_own(1, start, 0.01) == act_plain(1, start, 0.01)
    got, want = act_own(2, later, 1.2), act_plain(2, later, 1.2)
    assert (got.v, got.w) == (want.v, want.w)
    assert len(own._held) <= 2  # what is older than a heartbeat is let go


def test_an_agent_predicting_its_own_pose_carries_the_leader_to_the_same_instant():
    # the leader's state of 0.005 s reaches the agent at 0.02 s: the agent acts
    # on the leader where its arc takes it by then, as one without the option
    # would on the state of 0.02 s (the reference and the pose are of one time;
    # the obstacle far: the reference is live, not frozen)
    far = (6.0, 6.0)
    pose = (-0.2, 1.0, 0.4)
    got = _own_agent(True, far)[1](2, pose, 0.02, leader_at=0.005)
    want = _own_agent(False, far)[1](2, pose, 0.02)
    assert not got.frozen and not want.frozen
    assert (got.v, got.w) == pytest.approx((want.v, want.w), rel=1e-12, abs=1e-12)
    assert (got.ref_x, got.ref_y) == pytest.approx((want.ref_x, want.ref_y), abs=1e-12)
    late = _own_agent(False, far)[1](2, pose, 0.02, leader_at=0.005)
    assert abs(late.ref_x - want.ref_x) > 1e-3  # 0.015 s at 0.2 m/s: the leader as heard
