"""The in-memory runner carries out process faults; lockstep without a robot;
the small result-folder fixes (issue items 1, 4, 5)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from tests.conftest import finish_run, launch_run, small_raw
from zenform.config.scenario import ScenarioError, parse_scenario
from zenform.config.settings import RunSettings
from zenform.experiments.faults import (
    fault_report,
    read_fault_report,
    robots_mask,
    robots_of_mask,
)
from zenform.nodes.inproc import run_inproc
from zenform.outputs.recording import load_record, read_events

# fast lockstep waits: a stopped agent costs the run one step timeout a step
FAST = {"step_timeout": 0.05, "watchdog": 0.1}


def _faulted(fault: dict[str, Any], n: int = 4, duration: float = 4.0) -> Any:
    raw = small_raw(n=n, duration=duration, dt=0.02)
    raw["faults"] = [fault]
    return parse_scenario(raw)


def _fault_events(out: Path) -> list[tuple[str, float]]:
    return [(e["kind"], e["t"]) for e in read_events(out) if e["kind"].startswith("fault")]


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_killed_agent_stops_and_its_robot_is_watchdog_stopped(tmp_path, mode):
    sc = _faulted({"at": 1.0, "kind": "kill_agent", "robot": 3})
    seen: dict[str, Any] = {}

    def grab(now, world, agents, leader):
        seen["agents"] = [a.i for a in agents]

    run_inproc(sc, RunSettings(mode=mode, **FAST), tmp_path, hook=grab)
    tr, _ = load_record(tmp_path)
    events = read_events(tmp_path)
    assert _fault_events(tmp_path) == [("fault", 1.0)]
    assert any(e["kind"] == "agent_lost" and e["robot"] == 3 for e in events)
    stop = [e["t"] for e in events if e["kind"] == "watchdog_stop" and e["robot"] == 3]
    assert stop and 1.0 <= stop[0] <= 1.3, stop
    after = tr.t > stop[0]
    assert np.all(tr.v[after, 3] == 0.0) and np.ptp(tr.pose[after, 3, 0]) == 0.0
    assert np.any(tr.v[tr.t < 1.0, 3] != 0.0)  # it did drive before
    assert np.any(tr.v[after, 0] != 0.0)  # the others drive on
    assert seen["agents"] == [0, 1, 2]  # its node is gone


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_stopped_agent_pauses_for_its_duration_then_resumes(tmp_path, mode):
    sc = _faulted({"at": 1.0, "kind": "stop_agent", "robot": 2, "duration": 1.0})
    run_inproc(sc, RunSettings(mode=mode, **FAST), tmp_path)
    tr, _ = load_record(tmp_path)
    events = read_events(tmp_path)
    assert _fault_events(tmp_path) == [("fault", 1.0), ("fault_end", 2.0)]
    stop = [e["t"] for e in events if e["kind"] == "watchdog_stop" and e["robot"] == 2]
    assert stop and 1.0 <= stop[0] < 2.0, stop
    paused = (tr.t > stop[0]) & (tr.t < 2.0)
    assert paused.any() and np.all(tr.v[paused, 2] == 0.0)
    assert np.any(tr.v[tr.t > 2.1, 2] != 0.0)  # commanded again
    assert not any(e["kind"] == "agent_lost" for e in events)  # alive all along


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_restarted_agent_rejoins_through_the_run_state(tmp_path, mode):
    sc = _faulted({"at": 1.0, "kind": "restart_agent", "robot": 1})
    seen: list[Any] = []

    def grab(now, world, agents, leader):
        if not seen or seen[-1] is not agents[1]:
            seen.append(agents[1])

    run_inproc(sc, RunSettings(mode=mode, **FAST), tmp_path, hook=grab)
    tr, _ = load_record(tmp_path)
    events = read_events(tmp_path)
    assert _fault_events(tmp_path) == [("fault", 1.0)]
    assert any(e["kind"] == "agent_lost" and e["robot"] == 1 for e in events)
    assert len(seen) == 2 and seen[1].started and seen[1].stats.computes > 0
    assert seen[1].next_step > 0 or mode == "realtime"
    assert np.any(tr.v[tr.t > 1.5, 1] != 0.0)


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_killed_and_restarted_leader(tmp_path, mode):
    raw = small_raw(n=3, duration=5.0, dt=0.02)
    raw["faults"] = [{"at": 1.0, "kind": "kill_leader"}, {"at": 3.0, "kind": "restart_leader"}]
    sc = parse_scenario(raw)
    run_inproc(sc, RunSettings(mode=mode, **FAST), tmp_path)
    tr, _ = load_record(tmp_path)
    events = read_events(tmp_path)
    assert _fault_events(tmp_path) == [("fault", 1.0), ("fault", 3.0)]
    lost = [e["t"] for e in events if e["kind"] == "leader_lost"]
    assert lost == [1.0], lost  # and none at the run's normal end
    gap = (tr.t > 1.2) & (tr.t < 3.0)
    assert tr.frozen[gap].all()  # no leader: every agent holds its reference
    assert np.ptp(tr.leader[gap, 0]) == 0.0  # nobody publishes the leader
    assert np.ptp(tr.leader[tr.t > 3.2, 0]) > 0.0  # the fresh leader does


def test_lockstep_runs_with_process_faults_are_deterministic(tmp_path):
    raw = small_raw(n=4, duration=4.0, dt=0.02)
    raw["faults"] = [
        {"at": 0.5, "kind": "stop_agent", "robot": 2, "duration": 0.5},
        {"at": 1.0, "kind": "kill_agent", "robot": 0},
        {"at": 1.5, "kind": "restart_agent", "robot": 3},
        {"at": 2.0, "kind": "kill_leader"},
        {"at": 2.5, "kind": "restart_leader"},
    ]
    sc = parse_scenario(raw)
    worlds = [run_inproc(sc, RunSettings(mode="lockstep", **FAST), tmp_path / k) for k in "ab"]
    a, _ = load_record(tmp_path / "a")
    b, _ = load_record(tmp_path / "b")
    for f in ("pose", "v", "w", "frozen", "leader"):
        assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True), f
    assert _fault_events(tmp_path / "a") == _fault_events(tmp_path / "b")
    assert len(_fault_events(tmp_path / "a")) == 6  # five faults and the stop's end
    # the stopped agent cost step timeouts: the metrics say so
    assert worlds[0].metrics["deterministic"] is False and worlds[0].step_timeouts > 0
    # and a perfect network lost nothing: what the stopped, killed and restarted
    # processes did not send is no loss (it was counted: 126 messages)
    assert worlds[0].metrics["lost_messages"] == 0


@pytest.mark.parametrize("interest", [True, False])
def test_a_stopped_agent_costs_lockstep_a_step_timeout_or_two_not_one_a_step(tmp_path, interest):
    """What a step timed out on is not waited for again until it is heard: worldsim
    waits once for the stopped agent's command, its neighbours once for its pose
    (all-to-all they then hold worldsim up once more), not at each of its 50
    paused steps; its robot is watchdog-stopped meanwhile and drives again after."""
    raw = small_raw(n=6, duration=4.0, dt=0.02)
    raw["runtime"] = {"interest": interest}
    raw["faults"] = [{"at": 1.0, "kind": "stop_agent", "robot": 2, "duration": 1.0}]
    sc = parse_scenario(raw)
    world = run_inproc(sc, RunSettings(mode="lockstep", **FAST), tmp_path)
    events = read_events(tmp_path)
    timeouts = [e for e in events if e["kind"] == "step_timeout"]
    assert 1 <= world.step_timeouts == len(timeouts) <= 2, timeouts
    assert any(2 in e["robots"] for e in timeouts)
    waits = [s["waits_timed_out"] for s in world.summaries.values()]
    assert len(waits) == 6 and max(waits) <= 1, waits
    tr, _ = load_record(tmp_path)
    stop = [e["t"] for e in events if e["kind"] == "watchdog_stop" and e["robot"] == 2]
    assert stop and 1.0 <= stop[0] < 2.0, stop
    assert np.all(tr.v[(tr.t > stop[0]) & (tr.t < 2.0), 2] == 0.0)
    assert np.any(tr.v[tr.t > 2.1, 2] != 0.0)  # commanded again
    assert np.any(tr.v[(tr.t > 1.1) & (tr.t < 2.0), 0] != 0.0)  # the others drove on


def test_a_step_timeout_in_memory_takes_few_rounds(tmp_path):
    """The in-memory runner skips ahead while nobody speaks: the default step
    timeout of 2 s (fake) took 20,000 rounds of polling every node, now fewer
    than 400 (counted, not timed)."""
    raw = small_raw(n=3, duration=1.0, dt=0.02)
    raw["faults"] = [{"at": 0.5, "kind": "stop_agent", "robot": 1, "duration": 0.1}]
    rounds = [0]

    def count(now, world, agents, leader):
        rounds[0] += 1

    world = run_inproc(parse_scenario(raw), RunSettings(mode="lockstep"), tmp_path, hook=count)
    assert world.step_timeouts >= 1  # it did wait the 2 s out
    quiet = 50 * 40  # a generous number of rounds for the 50 steps that moved
    assert rounds[0] < quiet + 400 * world.step_timeouts, (rounds, world.step_timeouts)


def test_a_reported_fault_must_name_a_process_fault():
    raw = small_raw(n=3)
    raw["faults"] = [
        {"at": 1.0, "kind": "partition", "duration": 1.0, "robots": [0]},
        {"at": 2.0, "kind": "kill_agent", "robot": 1},
    ]
    faults = parse_scenario(raw).faults
    assert read_fault_report(fault_report(1, "begin").params, faults) == (
        1,
        faults[1],
        "begin",
        False,
    )
    skipped = fault_report(1, "begin", skipped=True).params
    assert read_fault_report(skipped, faults) == (1, faults[1], "begin", True)
    for params in (
        {"index": 1, "edge": "begin", "skipped": 1},  # true or false only
        fault_report(0, "begin").params,  # worldsim records network faults itself
        fault_report(1, "end").params,  # only a stop has an end
        {"index": 7, "edge": "begin"},
        {"index": True, "edge": "begin"},
    ):
        with pytest.raises(ValueError):
            read_fault_report(params, faults)
    assert robots_of_mask(robots_mask({0, 3, 999})) == {0, 3, 999}
    assert robots_of_mask("zz") is None and robots_of_mask(5) is None
    assert len(robots_mask(set(range(1000)))) <= 256


def test_without_an_executor_no_process_fault_is_recorded(tmp_path):
    """As under docker compose: nobody carries out the faults, so none is recorded."""
    from zenform.nodes.world import WorldNode
    from zenform.transport.memory import InMemoryBus
    from zenform.transport.wire import Keys

    raw = small_raw(n=2, duration=0.2, dt=0.02)
    raw["faults"] = [
        {"at": 0.02, "kind": "kill_agent", "robot": 1},
        {"at": 0.04, "kind": "cut_pose_feed", "robot": 0, "duration": 0.02},
    ]
    sc = parse_scenario(raw)
    world = WorldNode(InMemoryBus(), Keys("zenform/x"), sc, RunSettings(mode="realtime"), tmp_path)
    world.start(0.0)
    world.poll(0.0)
    world.poll(100.0)  # start without anyone
    now = world.wall0
    while not world.done and now < world.wall0 + 10:
        world.tick(now)
        world.poll(now)
        now += sc.dt
    assert _fault_events(tmp_path) == [("fault", 0.04), ("fault_end", 0.06)]


def test_lockstep_does_not_wait_for_a_robot_absent_at_the_start(tmp_path):
    sc = parse_scenario(small_raw(n=4, duration=2.0, dt=0.02))
    settings = RunSettings(mode="lockstep", start_timeout=1.0)
    world = run_inproc(sc, settings, tmp_path, robots=[0, 1, 2])
    assert world.done and world.step == sc.n_steps
    assert world.step_timeouts == 0
    assert world.metrics["deterministic"] is True
    events = read_events(tmp_path)
    assert [e["robots"] for e in events if e["kind"] == "start_without"] == [[3]]
    assert not any(e["kind"] == "step_timeout" for e in events)
    tr, _ = load_record(tmp_path)
    assert np.all(tr.v[:, 3] == 0.0) and np.any(tr.v[:, 0] != 0.0)
    assert all(s["waits_timed_out"] == 0 for s in world.summaries.values())


def test_realtime_first_row_is_not_nan_and_no_leader_lost_at_the_end(tmp_path):
    sc = parse_scenario(small_raw(n=3, duration=2.0, dt=0.02))
    world = run_inproc(sc, RunSettings(mode="realtime"), tmp_path)
    tr = np.load(tmp_path / "trajectory.npz")
    assert not np.isnan(tr["leader"]).any() and not np.isnan(tr["desired"]).any()
    # row 0 holds what was heard by the first step: the leader a step's travel behind row 1
    assert np.allclose(tr["leader"][0], tr["leader"][1], atol=0.2 * 0.02 + 1e-9)
    kinds = [e["kind"] for e in read_events(tmp_path)]
    assert "leader_lost" not in kinds and "agent_lost" not in kinds
    assert world.metrics["deterministic"] is False  # realtime never is
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["deterministic"] is False


def test_a_typo_inside_robots_ring_is_named():
    raw = small_raw(n=3)
    raw["robots"]["ring"] = {"raduis": 4.0, "count": 3}
    with pytest.raises(ScenarioError, match=r"robots\.ring\.raduis: unknown key"):
        parse_scenario(raw)


@pytest.mark.zenoh
def test_zenform_run_lockstep_without_one_robot(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(tomli_w.dumps(small_raw(n=4, duration=1.0, dt=0.02)))
    out = tmp_path / "run"
    args = [str(f), "--out", str(out), "--run-mode", "lockstep", "--robots", "0-2"]
    args += ["--start-timeout", "5", "--quiet", "--no-rerun", "--no-report"]
    code, log = finish_run(launch_run(args), 180)
    assert code == 0, log
    m = json.loads((out / "metrics.json").read_text())
    assert m["step_timeouts"] == 0 and m["deterministic"] is True, m
    events = read_events(out)
    assert [e["robots"] for e in events if e["kind"] == "start_without"] == [[3]]
    assert "leader_lost" not in [e["kind"] for e in events]


def test_a_long_step_timeout_in_memory_ends(tmp_path):
    """The runner's skip ahead grows with the quiet rounds up to a cap: 15 s of
    quiet made 2 ** rounds overflow a float (OverflowError)."""
    raw = small_raw(n=3, duration=1.0, dt=0.02)
    raw["faults"] = [{"at": 0.5, "kind": "stop_agent", "robot": 1, "duration": 0.3}]
    settings = RunSettings(mode="lockstep", step_timeout=15.0)
    world = run_inproc(parse_scenario(raw), settings, tmp_path)
    assert world.done and world.step_timeouts >= 1


def test_lockstep_holds_a_process_fault_s_step_until_its_executor_reports_it(tmp_path):
    """The launcher sees the run's step only through status (0.2 s apart): a
    lockstep worldsim waits at the fault's step for its report, so the fault acts
    at its step, not where the launcher happened to look (it came 0.48 s late)."""
    from zenform.nodes.world import WorldNode
    from zenform.transport.memory import InMemoryBus
    from zenform.transport.wire import Keys, encode

    raw = small_raw(n=2, duration=0.2, dt=0.02)
    raw["faults"] = [
        {"at": 0.04, "kind": "kill_agent", "robot": 1},
        {"at": 0.1, "kind": "restart_leader"},
    ]
    sc = parse_scenario(raw)
    keys, bus = Keys("zenform/x"), InMemoryBus()
    settings = RunSettings(mode="lockstep", start_timeout=1.0, step_timeout=2.0)
    world = WorldNode(bus, keys, sc, settings, tmp_path)
    world.start(0.0)
    world.poll(0.0)
    world.poll(5.0)  # started without anyone: no command is awaited
    now = 5.0
    for _ in range(50):  # far more polls than the steps before the fault
        now += 0.01
        world.poll(now)
    assert world.step == 2  # the fault's step: its report has not come
    bus.publish(keys.control(), encode(fault_report(0, "begin")))
    for _ in range(10):
        now += 0.01
        world.poll(now)
    assert world.step == 5  # the next fault's step: held again
    now += 2.5  # past step_timeout without its report: the run goes on, and says so
    while not world.done and now < 20.0:
        now += 0.01
        world.poll(now)
    assert world.done
    events = read_events(tmp_path)
    assert _fault_events(tmp_path) == [("fault", 0.04)]  # the unreported one did not happen
    (timeout,) = [e for e in events if e["kind"] == "step_timeout"]
    assert timeout["t"] == pytest.approx(0.1) and timeout["leader"] is False
    assert timeout["faults"] == ["restart_leader at t=0.1 s (begin)"]
    assert world.metrics["deterministic"] is False


def test_a_skipped_report_releases_the_step_and_records_nothing(tmp_path):
    from zenform.nodes.world import WorldNode
    from zenform.transport.memory import InMemoryBus
    from zenform.transport.wire import Keys, encode

    raw = small_raw(n=2, duration=0.2, dt=0.02)
    raw["faults"] = [
        {"at": 0.04, "kind": "kill_agent", "robot": 1},
        {"at": 0.1, "kind": "kill_agent", "robot": 0},
    ]
    sc = parse_scenario(raw)
    keys, bus = Keys("zenform/x"), InMemoryBus()
    settings = RunSettings(mode="lockstep", start_timeout=1.0)
    world = WorldNode(bus, keys, sc, settings, tmp_path, run_token="t0k")
    world.start(0.0)
    world.poll(0.0)
    world.poll(5.0)
    now = 5.0
    for _ in range(20):
        now += 0.01
        world.poll(now)
    assert world.step == 2
    # without the run's token: anyone's, dropped (it would record what did not happen)
    bus.publish(keys.control(), encode(fault_report(0, "begin")))
    world.poll(now + 0.01)
    assert world.step == 2 and world.drops.snapshot().get("token") == 1
    early = fault_report(1, "begin")  # the second fault's, before its step
    early.params["run_token"] = "t0k"
    bus.publish(keys.control(), encode(early))
    world.poll(now + 0.01)
    assert world.drops.snapshot().get("fault_report") == 1
    forged = fault_report(0, "begin", skipped=True)
    forged.params["run_token"] = "t0k"
    bus.publish(keys.control(), encode(forged))
    bus.publish(keys.control(), encode(forged))  # a replay: taken once
    world.poll(now + 0.01)
    assert world.drops.snapshot().get("fault_report") == 2
    assert world._unreported(5) == ["kill_agent robot 0 at t=0.1 s (begin)"]  # still held
    while not world.done and now < 10.0:
        now += 0.01
        world.poll(now)
    assert world.done and world.step_timeouts == 1  # the second one's report never came
    assert _fault_events(tmp_path) == []


def test_the_launcher_reports_faults_it_cannot_carry_out_and_says_so(tmp_path):
    """A fault aimed at a robot `--robots` left out (or another host runs) is
    named at the start and reported skipped: it crashed the launcher (KeyError)."""
    from launch.main import FaultRunner

    raw = small_raw(n=3, duration=1.0, dt=0.02)
    raw["faults"] = [
        {"at": 0.2, "kind": "restart_agent", "robot": 2},
        {"at": 0.3, "kind": "stop_agent", "robot": 1, "duration": 0.1},
        {"at": 0.5, "kind": "kill_agent", "robot": 0},
    ]
    sc = parse_scenario(raw)
    reports: list[tuple[int, str, bool]] = []
    runner = FaultRunner(
        sc.faults,
        sc.dt,
        sc.n_steps,
        [],
        {"agent-0": ["true"]},  # agent 0 only, and no child alive to act on
        tmp_path,
        tmp_path / "pids.json",
        report=lambda n, edge, skipped: reports.append((n, edge, skipped)),
    )
    said = runner.not_here()
    assert len(said) == 2 and "agent-2 is not run here" in said[0]
    assert "agent-1" in said[1] and "not recorded" in said[1]
    runner.tick(9)
    assert reports == []
    runner.tick(14)
    assert reports == [(0, "begin", True)]
    runner.tick(15)  # step_of(0.3) = 15: due by worldsim's step, not by a float time
    assert reports == [(0, "begin", True), (1, "begin", True)]
    runner.tick(100)
    assert reports[2:] == [(1, "end", True), (2, "begin", True)]


def test_a_fault_past_the_run_never_happens_and_a_stop_ends_with_it():
    """As late_faults warns: a fault from the run's last step on is not carried
    out; a stop that would outlast the run is ended with it (the stopped agent
    then sends its summary; it was never resumed)."""
    from zenform.experiments.faults import process_schedule

    raw = small_raw(n=2, duration=1.0, dt=0.02)
    raw["faults"] = [
        {"at": 0.9, "kind": "stop_agent", "robot": 0, "duration": 5.0},
        {"at": 1.0, "kind": "kill_agent", "robot": 1},
    ]
    sc = parse_scenario(raw)
    sched = [(k, n, e) for k, n, _, e in process_schedule(sc.faults, sc.dt, sc.n_steps)]
    assert sched == [(45, 0, "begin"), (50, 0, "end")]


def test_the_launcher_resumes_no_process_it_did_not_stop(tmp_path):
    """A stop's end after its agent was killed (or restarted) meanwhile, and a
    second stop of a stopped agent, are skipped as the in-memory runner skips
    them: the launcher reported them carried out."""
    from launch.main import FaultRunner
    from launch.proc import Child

    raw = small_raw(n=2, duration=2.0, dt=0.02)
    raw["faults"] = [
        {"at": 0.2, "kind": "stop_agent", "robot": 0, "duration": 0.6},
        {"at": 0.3, "kind": "stop_agent", "robot": 0, "duration": 0.1},
        {"at": 0.6, "kind": "kill_agent", "robot": 0},
    ]
    sc = parse_scenario(raw)
    child = Child("agent-0", ["sleep", "60"], tmp_path / "agent-0.log")
    reports: list[tuple[int, str, bool]] = []
    try:
        runner = FaultRunner(
            sc.faults,
            sc.dt,
            sc.n_steps,
            [child],
            {"agent-0": child.argv},
            tmp_path,
            tmp_path / "pids.json",
            report=lambda n, edge, skipped: reports.append((n, edge, skipped)),
        )
        runner.tick(30)  # the stops, then the kill
        child.proc.wait(timeout=10)  # gone before the first stop's end comes
        runner.tick(sc.n_steps)
    finally:
        child.signal(9)
    assert reports == [
        (0, "begin", False),  # stopped
        (1, "begin", True),  # stopped already
        (1, "end", True),  # not its stop
        (2, "begin", False),  # killed
        (0, "end", True),  # nothing left to resume
    ]


def test_in_memory_a_fault_on_a_robot_not_run_is_skipped_as_by_the_launcher(tmp_path):
    """With --robots leaving robot 2 out, a restart_agent of it started an agent
    the run never had (the launcher skips it: "not run here")."""
    raw = small_raw(n=3, duration=1.0, dt=0.02)
    raw["faults"] = [{"at": 0.2, "kind": "restart_agent", "robot": 2}]
    sc = parse_scenario(raw)
    settings = RunSettings(mode="lockstep", start_timeout=1.0)
    world = run_inproc(sc, settings, tmp_path, robots=[0, 1])
    assert world.done and _fault_events(tmp_path) == []
    tr, _ = load_record(tmp_path)
    assert np.all(tr.v[:, 2] == 0.0) and np.any(tr.v[:, 0] != 0.0)
    assert world.step_timeouts == 0
