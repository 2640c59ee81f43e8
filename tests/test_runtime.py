"""The distributed runtime for real: `zenform run` over Zenoh on loopback.

Each test starts the launcher as a child in its own process group, bounds
it in time, and kills the group if anything is left.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from launch.proc import NODE_NICE, autogroup_nice, may_take_nice
from tests.conftest import SCENARIOS, finish_run, launch_run, small_raw
from zenform.config.scenario import load_scenario
from zenform.law.simulate import Trajectory, simulate
from zenform.outputs.metrics import compute_metrics
from zenform.outputs.recording import load_record, read_events
from zenform.transport.wire import Keys, Pose, encode
from zenform.transport.zenoh_bus import free_tcp_port, make_config, open_bus

pytestmark = pytest.mark.zenoh


_launch, _finish = launch_run, finish_run


def _no_process_left(pids: dict[str, int]) -> list[str]:
    left = []
    for name, pid in pids.items():
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        left.append(name)
        os.killpg(pid, signal.SIGKILL)  # clean up whatever a failing test leaves
    return left


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    f = tmp_path / "tiny.toml"
    f.write_text(tomli_w.dumps(small_raw(n=4, duration=3.0, obstacles=[[-2.0, 0.0]])))
    return f


def test_lockstep_run_equals_the_reference_simulator(tmp_path: Path, tiny: Path) -> None:
    out = tmp_path / "run"
    p = _launch([str(tiny), "--out", str(out), "--run-mode", "lockstep", "--quiet"])
    code, log = _finish(p, 120)
    assert code == 0, log
    ref = simulate(load_scenario(tiny))
    tr = Trajectory.load(out / "trajectory.npz")
    assert tr.pose.shape == ref.pose.shape
    assert np.abs(tr.pose - ref.pose).max() <= 1e-9
    assert np.array_equal(tr.frozen, ref.frozen) and np.allclose(tr.desired, ref.desired, atol=1e-9)
    lat = json.loads((out / "latency.json").read_text())
    assert lat["step_timeouts"] == 0 and lat["sense_act_ms"]["count"] == 4 * 300
    # the launcher's provenance.json, which the worldsim it started leaves alone
    assert json.loads((out / "provenance.json").read_text())["command"][:2] == ["zenform", "run"]
    # each agent measured its clock against worldsim's over Zenoh: one host, so
    # worldsim's stamp lies within the round trip and the offset is exactly 0
    # (however long the round trip took on a busy machine)
    clocks = [a["clock"] for a in lat["agents"].values()]
    ok = [c["measured"] and c["offset_ms"] == 0.0 and c["error_ms"] > 0 for c in clocks]
    assert all(ok), clocks
    assert {"report.png", "run.rrd", "metrics.json", "scenario.toml"} <= {
        f.name for f in out.iterdir()
    }
    assert _no_process_left(json.loads((out / "pids.json").read_text())) == []


def test_the_recording_is_one_rerun_recording_of_the_whole_run(tmp_path: Path, tiny: Path) -> None:
    rr_chunk = pytest.importorskip("rerun.chunk")
    out = tmp_path / "run"
    code, log = _finish(_launch([str(tiny), "--out", str(out), "--quiet", "--no-report"]), 120)
    assert code == 0, log
    reader = rr_chunk.RrdReader(out / "run.rrd")
    recs = reader.recordings()
    assert len(recs) == 1  # worldsim's and the leader's parts share the launcher's id
    paths = {c.entity_path for c in reader.stream(store=recs[0])}
    assert {"/world/robots/0/body", "/world/leader/body", "/world/obstacles/range"} <= paths
    assert any(p.startswith("/robots/3/series/") for p in paths)


def _long_realtime_run(tmp_path: Path, chunks: int) -> tuple[subprocess.Popen[bytes], Path]:
    """A 3-robot realtime run far longer than any test, launched and recording:
    returned once its record/ holds `chunks` chunks (within 60 s), with its folder."""
    f = tmp_path / "long.toml"
    f.write_text(tomli_w.dumps(small_raw(n=3, duration=600.0, dt=0.02)))
    out = tmp_path / "run"
    p = _launch([str(f), "--out", str(out), "--run-mode", "realtime", "--quiet", "--no-report"])
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if len(list((out / "record").glob("chunk-*.npz"))) >= chunks:
            return p, out
        time.sleep(0.2)
    os.killpg(p.pid, signal.SIGKILL)
    pytest.fail(f"the run never recorded {chunks} chunk(s)")


def test_ctrl_c_leaves_no_process_and_a_readable_recording(tmp_path: Path) -> None:
    p, out = _long_realtime_run(tmp_path, chunks=1)
    pids = json.loads((out / "pids.json").read_text())
    # a realtime run's nodes run ahead of the machine's other work (--nice), where allowed
    want = NODE_NICE if may_take_nice(NODE_NICE) else os.getpriority(os.PRIO_PROCESS, 0)
    for name, pid in pids.items():
        assert os.getpriority(os.PRIO_PROCESS, pid) == want, name
        assert autogroup_nice(pid) in (None, want), name
    p.send_signal(signal.SIGINT)
    code, log = _finish(p, 60)
    assert code == 130, log
    assert _no_process_left(pids) == []
    tr, bad = load_record(out)
    assert bad == 0 and tr.t.size >= 200
    assert "run_interrupted" in [e["kind"] for e in read_events(out)]
    m = json.loads((out / "metrics.json").read_text())
    assert m["samples"] == tr.t.size  # worldsim wrote results from what it had
    assert "(interrupted)" in log  # the summary says its figures are of part of a run


def _parent(pid: int) -> int:
    for ln in Path(f"/proc/{pid}/status").read_text().splitlines():
        if ln.startswith("PPid:"):
            return int(ln.split()[1])
    raise AssertionError(f"no PPid for {pid}")


@pytest.mark.skipif(not may_take_nice(NODE_NICE), reason="may not raise a priority here")
def test_a_launcher_started_from_a_shared_session_routes_at_the_nodes_priority(
    tmp_path: Path,
) -> None:
    # as from a terminal or make: the launcher shares its caller's session (here
    # pytest's; a process group of its own, to clean up). Its router must not stay
    # at the caller's priority while the nodes run at --nice: it runs itself again
    # in a session of its own, and Ctrl-C reaches it through the first.
    f = tmp_path / "long.toml"
    f.write_text(tomli_w.dumps(small_raw(n=3, duration=600.0, dt=0.02)))
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "launch.cli", "run", str(f), "--out", str(out)]
    p = subprocess.Popen(
        [*argv, "--run-mode", "realtime", "--quiet", "--no-report"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        process_group=0,
    )
    inner = None
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not list((out / "record").glob("chunk-*.npz")):
            time.sleep(0.2)
        pids = json.loads((out / "pids.json").read_text())
        inner = _parent(pids["worldsim"])
        assert inner != p.pid and _parent(inner) == p.pid
        assert os.getsid(inner) == inner and os.getsid(p.pid) == os.getsid(0)
        assert os.getpriority(os.PRIO_PROCESS, inner) == NODE_NICE
        assert autogroup_nice(inner) in (None, NODE_NICE)
        assert autogroup_nice(p.pid) == autogroup_nice(os.getpid())  # the caller's untouched
        p.send_signal(signal.SIGINT)
        code, log = _finish(p, 60)
        assert code == 130, log
        assert _no_process_left({**pids, "launcher": inner}) == []
        m = json.loads((out / "metrics.json").read_text())
        assert m["samples"] > 0  # worldsim wrote results from what it had
    finally:
        for pid in (p.pid, inner):
            if pid is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(pid, signal.SIGKILL)


def test_malformed_messages_on_the_run_keys_are_counted_and_ignored(tmp_path: Path) -> None:
    port = free_tcp_port()
    f = tmp_path / "s.toml"
    f.write_text(tomli_w.dumps(small_raw(n=3, duration=4.0)))
    out = tmp_path / "run"
    ns = "zenform/fuzzed"
    p = _launch(
        [
            str(f),
            "--out",
            str(out),
            "--run-mode",
            "lockstep",
            "--quiet",
            "--no-report",
            "--namespace",
            ns,
            "--listen",
            f"tcp/127.0.0.1:{port}",
        ]
    )
    keys = Keys(ns)
    bus = open_bus(make_config("client", connect=[f"tcp/127.0.0.1:{port}"]), connect_timeout=30)
    try:
        deadline = time.monotonic() + 30
        while not bus.wait_subscribers(keys.cmd(0), timeout=0.5):
            assert time.monotonic() < deadline, "worldsim never subscribed"
        bad = [
            b"\x00garbage",
            b"\x96\x01\x02",
            encode(Pose(robot=2, step=0, t=0.0, x=0, y=0, theta=0)),
        ]
        for _ in range(20):
            for key in (keys.cmd(0), keys.pose(1), keys.leader(), keys.telemetry(1)):
                for payload in bad:
                    bus.publish(key, payload)
            time.sleep(0.02)
    finally:
        bus.close()
    code, log = _finish(p, 120)
    assert code == 0, log
    m = json.loads((out / "metrics.json").read_text())
    assert m["dropped_messages"] > 0 and m["collisions"] == 0
    tr = Trajectory.load(out / "trajectory.npz")
    assert tr.t.size == 400 and np.isfinite(tr.pose).all()


def test_two_namespaces_never_cross(tmp_path: Path) -> None:
    port = free_tcp_port()
    ends = [f"tcp/127.0.0.1:{port}"]
    a = open_bus(make_config("router", listen=ends, extra={"scouting/delay": 0}))
    b = open_bus(make_config("client", connect=ends), connect_timeout=10)
    c = open_bus(make_config("client", connect=ends), connect_timeout=10)
    try:
        seen: list[str] = []
        ka, kb = Keys("zenform/run-a"), Keys("zenform/run-b")
        b.subscribe(ka.everything(), lambda key, payload: seen.append(key))
        assert c.wait_subscribers(ka.pose(0), timeout=5)
        for i in range(5):
            c.publish(kb.pose(i), b"x")
            c.publish(kb.cmd(i), b"x")
        # the control: run a's own key does arrive (re-sent until it does, bounded:
        # the first put after matching can race the route; crossing is what is tested)
        deadline = time.monotonic() + 10
        while not seen and time.monotonic() < deadline:
            c.publish(ka.pose(0), b"x")
            time.sleep(0.1)
        for i in range(5):  # run b's keys again, now that the route surely stands
            c.publish(kb.pose(i), b"x")
        time.sleep(0.3)
        assert seen and set(seen) == {ka.pose(0)}
    finally:
        for bus in (c, b, a):
            bus.close()


# The robots' bases are limited to 2 m/s (control.v_max), as real bases are.
# Unlimited, the paper's law commands 13 m/s through the barrier, and its APF
# gradient grows without bound as two bodies near r: on this 2-core machine,
# where 17 processes at 100 Hz see tens of ms of sense→act latency, one late
# command near contact was seen to ask for 87 km/s (docs/performance.md,
# "The consequence for the formation").
# The reference simulator with the same limit has no collision (test_simulate).
PAPER_REALTIME_V_MAX = 2.0


@contextlib.contextmanager
def one_core_busy() -> Iterator[subprocess.Popen[bytes]]:
    """A process spinning on one core for as long as the block runs (CI machines
    are shared: a realtime run must keep up with a busy neighbour)."""
    spin = subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True)
    try:
        yield spin
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(spin.pid, signal.SIGKILL)
        spin.wait(timeout=10)


@pytest.mark.slow
def test_realtime_shortened_paper_scenario_converges_without_collisions(tmp_path: Path) -> None:
    """The paper's 90 s at speed 1, 15 agents at 100 Hz, while one core is busy."""
    out = tmp_path / "run"
    with one_core_busy() as spin:
        p = _launch(
            [
                str(SCENARIOS / "paper.toml"),
                "--set",
                "scenario.duration=90",
                "--set",
                f"control.v_max={PAPER_REALTIME_V_MAX}",
                "--out",
                str(out),
                "--run-mode",
                "realtime",
                "--speed",
                "1",
                "--quiet",
                "--no-rerun",
                "--no-report",
            ]
        )
        code, log = _finish(p, 240)
        assert spin.poll() is None  # the neighbour kept spinning the whole run
    assert code == 0, log
    sc = load_scenario(out / "scenario.toml")
    tr = Trajectory.load(out / "trajectory.npz")
    m = compute_metrics(tr, sc)
    assert m["collisions"] == 0, m
    assert m["settled"] and m["final_max_position_error"] < 0.1, m
    lat = json.loads((out / "latency.json").read_text())
    assert lat["in_range_unheard_total"] == 0  # spatial interest heard every robot in range


def test_killing_worldsim_mid_run_leaves_a_prefix_that_report_rebuilds(tmp_path: Path) -> None:
    p, out = _long_realtime_run(tmp_path, chunks=2)
    pids = json.loads((out / "pids.json").read_text())
    os.kill(pids["worldsim"], signal.SIGKILL)  # no chance to write anything more
    code, _ = _finish(p, 60)
    assert code != 0 and not (out / "trajectory.npz").exists()

    assert _no_process_left(pids) == []
    rebuilt = subprocess.run(
        [sys.executable, "-m", "launch.cli", "report", str(out)], capture_output=True, timeout=120
    )
    assert rebuilt.returncode == 0, rebuilt.stderr.decode()[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    tr = Trajectory.load(out / "trajectory.npz")
    assert m["samples"] == tr.t.size >= 400 and (out / "report.png").exists()
    assert np.allclose(np.diff(tr.t), 0.02)  # a clean prefix, no gap
