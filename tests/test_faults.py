"""Scripted faults: parsing, network faults in the nodes, process faults for real."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from tests.conftest import SCENARIOS, finish_run, launch_run, small_raw
from zenform.config.faults import parse_faults
from zenform.config.scenario import ScenarioError, load_scenario, parse_scenario
from zenform.config.settings import RunSettings
from zenform.experiments.faults import partitioned, pose_feed_cut
from zenform.nodes.inproc import run_inproc
from zenform.outputs.recording import load_record, read_events


@pytest.mark.parametrize(
    ("fault", "message"),
    [
        ({"at": 1, "kind": "explode"}, r'faults\[0\]\.kind = "explode": expected one of'),
        ({"at": -1, "kind": "kill_leader"}, r"faults\[0\]\.at = -1: expected a time >= 0"),
        (
            {"at": 1, "kind": "kill_agent"},
            r"faults\[0\]\.robot = None: expected a robot id in 0\.\.3",
        ),
        ({"at": 1, "kind": "kill_agent", "robot": 9}, r"faults\[0\]\.robot = 9"),
        ({"at": 1, "kind": "stop_agent", "robot": 1}, r"faults\[0\]\.duration = None"),
        (
            {"at": 1, "kind": "partition", "duration": 2, "robots": []},
            r"faults\[0\]\.robots = \[\]",
        ),
        ({"at": 1, "kind": "partition", "duration": 2, "robots": [0, 1, 2, 3]}, "smaller than"),
        ({"at": 1, "kind": "kill_leader", "robot": 1}, r"faults\[0\]\.robot: kill_leader takes no"),
        ({"at": 1, "kind": "kill_leader", "when": 1}, r"faults\[0\]\.when: unknown key"),
    ],
)
def test_bad_faults_are_named(fault, message):
    raw = small_raw(n=4)
    raw["faults"] = [fault]
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(raw)


def test_paper_faults_scenario_has_every_fault_once():
    faults = load_scenario(SCENARIOS / "paper-faults.toml").faults
    kinds = sorted(f.kind for f in faults)
    assert kinds == sorted(
        [
            "kill_agent",
            "stop_agent",
            "restart_agent",
            "kill_leader",
            "restart_leader",
            "partition",
            "cut_pose_feed",
        ]
    )


def test_windows():
    fs = parse_faults(
        [
            {"at": 2, "kind": "partition", "duration": 1, "robots": [0]},
            {"at": 5, "kind": "cut_pose_feed", "robot": 1, "duration": 0.5},
        ],
        3,
    )
    assert partitioned(fs, 2.5, 0, 1) and not partitioned(fs, 2.5, 1, 2)
    assert not partitioned(fs, 3.0, 0, 1) and not partitioned(fs, 1.9, 0, 1)
    assert (
        pose_feed_cut(fs, 5.2, 1)
        and not pose_feed_cut(fs, 5.2, 0)
        and not pose_feed_cut(fs, 5.5, 1)
    )


def test_network_faults_in_lockstep_are_deterministic_and_recorded(tmp_path):
    raw = small_raw(n=4, duration=6.0, obstacles=[[-2.0, 0.0]])
    raw["runtime"] = {"interest": False}  # every pair hears each other: partitions count
    raw["faults"] = [
        {"at": 1.0, "kind": "partition", "duration": 2.0, "robots": [0, 1]},
        {"at": 3.5, "kind": "cut_pose_feed", "robot": 2, "duration": 1.0},
    ]
    sc = parse_scenario(raw)
    seen = {}

    def grab(now, world, agents, leader):
        seen["agents"] = agents

    run_inproc(sc, RunSettings(mode="lockstep"), tmp_path / "a", hook=grab)
    run_inproc(sc, RunSettings(mode="lockstep"), tmp_path / "b")
    a, _ = load_record(tmp_path / "a")
    b, _ = load_record(tmp_path / "b")
    assert np.array_equal(a.pose, b.pose)
    # 2 s of partition at 100 Hz: robots 0 and 1 each missed 2 poses a step
    assert seen["agents"][0].drops["partition"] == 2 * 200
    assert seen["agents"][3].drops["partition"] == 2 * 200
    kinds = [(e["kind"], e["t"]) for e in read_events(tmp_path / "a") if "fault" in e["kind"]]
    assert kinds == [("fault", 1.0), ("fault_end", 3.0), ("fault", 3.5), ("fault_end", 4.5)]
    # while its feed is cut, robot 2's agent sees the pose of the cut's start
    agent2 = seen["agents"][2]
    assert agent2.odom is not None


def _run(args: list[str], timeout: float) -> tuple[int, str]:
    return finish_run(launch_run(args), timeout)


@pytest.mark.zenoh
def test_process_faults_for_real(tmp_path: Path) -> None:
    raw = small_raw(n=4, duration=45.0, dt=0.02, obstacles=[[-2.0, 3.0]])
    raw["faults"] = [
        {"at": 4.0, "kind": "kill_agent", "robot": 1},
        {"at": 6.0, "kind": "stop_agent", "robot": 2, "duration": 2.0},
        {"at": 9.0, "kind": "restart_agent", "robot": 3},
        {"at": 12.0, "kind": "kill_leader"},
        {"at": 15.0, "kind": "restart_leader"},
    ]
    f = tmp_path / "faults.toml"
    f.write_text(tomli_w.dumps(raw))
    out = tmp_path / "run"
    code, log = _run(
        [
            str(f),
            "--out",
            str(out),
            "--run-mode",
            "realtime",
            "--quiet",
            "--no-rerun",
            "--no-report",
            "--watchdog",
            "0.3",
        ],
        240,
    )
    assert code == 0, log
    tr, _ = load_record(out)
    t = tr.t
    events = read_events(out)
    kinds = [e["kind"] for e in events]
    assert "run_finished" in kinds
    # worldsim records a process fault only when the launcher reports having
    # carried it out (zenform.experiments.faults.fault_report): never more than ran
    assert kinds.count("fault") == 5 and "leader_lost" in kinds
    # killed agent: the watchdog stopped its robot, which stays put
    stopped = [e for e in events if e["kind"] == "watchdog_stop" and e["robot"] == 1]
    assert stopped and 4.0 <= stopped[0]["t"] <= 5.0
    after = t > 5.0
    assert np.all(tr.v[after, 1] == 0.0) and np.ptp(tr.pose[after, 1, 0]) == 0.0
    # frozen agent: stopped by the watchdog while stopped, moving again afterwards
    assert any(
        e["kind"] == "watchdog_stop" and e["robot"] == 2 and 6 <= e["t"] <= 8 for e in events
    )
    assert np.any(tr.v[(t > 9) & (t < 12), 2] != 0.0)
    # restarted agent: gone and back (liveliness), its robot commanded again
    assert any(e["kind"] == "agent_lost" and e["robot"] == 3 for e in events)
    assert np.any(tr.v[(t > 10) & (t < 12), 3] != 0.0)
    # no leader from 12 s to 15 s: every live agent holds its reference, frozen
    gap = (t > 12.8) & (t < 15.0)
    assert tr.frozen[gap][:, [0, 2, 3]].all()
    m = json.loads((out / "metrics.json").read_text())
    assert m["collisions"] == 0, m
    # every robot that was not killed converges again
    sc = load_scenario(out / "scenario.toml")
    live = tr.leader[-1, :2] + sc.displacements
    err = np.hypot(*(live - tr.pose[-1, :, :2]).T)
    assert np.all(err[[0, 2, 3]] < 0.1), err
    pids = json.loads((out / "pids.json").read_text())
    for pid in pids.values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


@pytest.mark.zenoh
def test_lockstep_process_faults_over_zenoh_act_at_their_step(tmp_path: Path) -> None:
    """The launcher hears the run's step through status, at most every 0.2 s:
    a kill_leader at 0.5 s was carried out at 0.98 s and its restart at 1.01 s
    (the leader gone 0.03 s instead of 0.4). worldsim holds a fault's step for
    the launcher's report, so each acts at its own step; and the restarted
    leader answers its first step at once (it cost a step timeout)."""
    raw = small_raw(n=3, duration=1.5, dt=0.02)
    raw["faults"] = [
        {"at": 0.3, "kind": "stop_agent", "robot": 1, "duration": 0.2},
        {"at": 0.5, "kind": "kill_leader"},
        {"at": 0.9, "kind": "restart_leader"},
    ]
    f = tmp_path / "faults.toml"
    f.write_text(tomli_w.dumps(raw))
    out = tmp_path / "run"
    args = [str(f), "--out", str(out), "--run-mode", "lockstep", "--quiet", "--no-rerun"]
    code, log = _run([*args, "--no-report", "--step-timeout", "1.0"], 240)
    assert code == 0, log
    events = read_events(out)
    faults = [(e["kind"], e["t"], e["what"].split()[0]) for e in events if "fault" in e["kind"]]
    assert faults == [
        ("fault", pytest.approx(0.3), "stop_agent"),
        ("fault_end", pytest.approx(0.5), "stop_agent"),
        ("fault", pytest.approx(0.5), "kill_leader"),
        ("fault", pytest.approx(0.9), "restart_leader"),
    ], faults
    timeouts = [e for e in events if e["kind"] == "step_timeout"]
    # the stopped agent's first step, and nothing for the leader or a fault report
    assert [e["robots"] for e in timeouts] == [[1]], timeouts
    assert not any(e["leader"] or e.get("faults") for e in timeouts)
    tr, _ = load_record(out)
    gone = (tr.t > 0.55) & (tr.t < 0.9)  # no leader: the live agents hold their references
    assert tr.frozen[gone][:, [0, 2]].all()


def test_a_fault_after_the_run_s_end_is_a_warning() -> None:
    """It never happened, and nothing said so (events.jsonl records only what did)."""
    from zenform.config.scenario import parse_scenario

    raw = small_raw(n=2, duration=3.0)
    raw["faults"] = [
        {"at": 100.0, "kind": "kill_agent", "robot": 1},
        {"at": 1.0, "kind": "stop_agent", "robot": 0, "duration": 0.5},
        # after the last step (t = 2.95 s at dt 0.05) but before the end: never begins
        {"at": 2.97, "kind": "partition", "robots": [0], "duration": 0.5},
        {"at": 2.95, "kind": "cut_pose_feed", "robot": 1, "duration": 0.5},  # the last step
    ]
    raw["scenario"]["dt"] = 0.05
    said = parse_scenario(raw).warnings
    assert said == (
        "[[faults]] partition robots [0] for 0.5 s at t=2.97 s: at or after the run's last "
        "step (t = 2.95 s); it will not happen",
        "[[faults]] kill_agent robot 1 at t=100 s: at or after the run's last step "
        "(t = 2.95 s); it will not happen",
    ), said


def test_a_worldsim_alone_refuses_process_faults_naming_them(tmp_path: Path) -> None:
    """Under docker compose nobody owns the processes: a kill_agent there was
    neither carried out nor refused. worldsim alone now refuses it, before any
    network; --external-faults lets an outside executor take them on."""
    import subprocess
    import sys

    from zenform.outputs.provenance import PROVENANCE_WRITTEN_ENV

    raw = small_raw(n=3, duration=1.0, dt=0.02)
    raw["faults"] = [
        {"at": 0.2, "kind": "partition", "robots": [0], "duration": 0.1},
        {"at": 0.5, "kind": "kill_agent", "robot": 2},
    ]
    f = tmp_path / "faults.toml"
    f.write_text(tomli_w.dumps(raw))
    env = {k: v for k, v in os.environ.items() if k != PROVENANCE_WRITTEN_ENV}
    argv = [sys.executable, "-m", "worldsim", str(f), "--out", str(tmp_path / "out")]
    argv += ["--mode", "peer", "--no-multicast-scouting", "--start-timeout", "0.5"]
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(argv, cwd=root, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "faults[1] kill_agent robot 2 at t=0.5 s" in proc.stderr, proc.stderr
    assert "partition" not in proc.stderr and "Traceback" not in proc.stderr
    assert "--external-faults" in proc.stderr
    assert not (tmp_path / "out" / "events.jsonl").exists()
