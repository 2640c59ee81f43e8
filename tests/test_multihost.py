"""A run spread over three "hosts": Linux network namespaces joined by veth pairs.

Topology (all of it inside namespaces this test creates; no interface or
address is added to the machine's own namespace)::

    zf-world-<tag>  br0 10.77.0.1/24 ── to-a ══ eth0 10.77.0.2/24  zf-a-<tag>
                                    └── to-b ══ eth0 10.77.0.3/24  zf-b-<tag>

zf-world runs `zenform run` (embedded router listening on tcp/10.77.0.1:7447,
worldsim, leader, agents 0-1); zf-a and zf-b run robots 2-3 and 4-5 (with
`zenform agents`, or one `zenform agent --robot i` each), connecting to the
router over their veth. Cutting the link of zf-b (`ip link set to-b down` in
zf-world) is a host dropping off the network without closing its connections.

Needs root (ip netns); skipped otherwise.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from tests.conftest import ROOT, small_raw
from zenform.config.scenario import load_scenario, parse_scenario
from zenform.law.simulate import Trajectory
from zenform.outputs.recording import load_record, read_events

pytestmark = pytest.mark.zenoh

PORT = 7447
WORLD_IP, A_IP, B_IP = "10.77.0.1", "10.77.0.2", "10.77.0.3"
DURATION = 30.0  # s of simulation = wall s (realtime, speed 1)
# the cut-off runs: the lease drop at CUT_AT + 12 s, then a stall of up to 10 s (below),
# then the stopped robots of the connected hosts catch up with the formation
CUT_DURATION = 50.0
DT = 0.02
WATCHDOG = 1.5  # wall s without commands before worldsim stops a robot
# Zenoh session lease: a silent session is dropped after this. Above zenoh's 10 s TCP
# linger: closing the dead host's links can stall the router for that long (below),
# and a shorter lease then expires the connected hosts' sessions too (docs/multi-host.md)
LEASE_MS = 12000
KEEP_ALIVE = 4  # keep-alives per lease
# worldsim hears of the lost sessions a lease after the cut or somewhat later (seen:
# 15.0 s with 12 s, one keep-alive interval more), and then some scheduling slack
LOST_WITHIN = LEASE_MS / 1000 * (1 + 1 / KEEP_ALIVE) + 3.0
RUN_TIMEOUT = CUT_DURATION + 75.0  # start-up (8 processes on a busy machine) + wind-down
CUT_AT = 8.0  # s of simulation time at which zf-b's link is cut
_seq = itertools.count()


# ---------------------------------------------------------------- helpers


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=15)


def _proc_table() -> dict[int, tuple[int, str]]:
    """pid -> (ppid, start time) of every process, from /proc."""
    out: dict[int, tuple[int, str]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        out[int(d.name)] = (int(fields[1]), fields[19])  # ppid, starttime
    return out


def _descendants(pid: int) -> dict[int, str]:
    """pid -> start time of every descendant of pid (children live in their own
    process groups, so killing the launcher's group alone would miss them)."""
    table = _proc_table()
    found: dict[int, str] = {}
    todo = [pid]
    while todo:
        parent = todo.pop()
        for p, (pp, start) in table.items():
            if pp == parent and p not in found:
                found[p] = start
                todo.append(p)
    return found


def _kill_group_of(pid: int, start: str | None = None) -> None:
    """SIGKILL pid's process group (or pid alone if it leads none), checking
    first that pid is still the process we saw (start time), never our group."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        if start is not None and _proc_table().get(pid, (0, ""))[1] != start:
            return
        pgid = os.getpgid(pid)
        if pgid == pid and pgid != os.getpgrp():
            os.killpg(pgid, signal.SIGKILL)
        else:
            os.kill(pid, signal.SIGKILL)


@dataclass
class Launched:
    name: str
    proc: subprocess.Popen[bytes]
    log: Path

    def tail(self, n: int = 3000) -> str:
        try:
            text = self.log.read_text(errors="replace")
        except OSError:
            return ""
        return f"--- {self.name} ({self.log}) ---\n{text[-n:]}"


@dataclass
class Procs:
    """Processes started by a test; every one stopped (with its children) at teardown."""

    logs: Path
    items: list[Launched] = field(default_factory=list)

    def start(self, name: str, netns: str, args: list[str]) -> Launched:
        log = self.logs / f"{name}.log"
        with open(log, "wb") as f:
            # `ip netns exec` execs the command: the pid is the python process's
            proc = subprocess.Popen(
                ["ip", "netns", "exec", netns, sys.executable, "-m", "launch.cli", *args],
                stdin=subprocess.DEVNULL,
                stdout=f,
                stderr=subprocess.STDOUT,
                cwd=ROOT,  # BLAS single-threaded: launch.cli sets it (launch/blas.py)
                start_new_session=True,
            )
        launched = Launched(name, proc, log)
        self.items.append(launched)
        return launched

    def stop(self, item: Launched, grace: float = 20.0) -> None:
        """SIGTERM (the launcher stops its children), then SIGKILL what is left."""
        p = item.proc
        kids = _descendants(p.pid) if p.poll() is None else {}
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=grace)
        if p.poll() is None:
            kids.update(_descendants(p.pid))
            _kill_group_of(p.pid)
            p.wait(timeout=10)
        for pid, start in kids.items():
            _kill_group_of(pid, start)

    def logs_text(self) -> str:
        return "\n".join(i.tail() for i in self.items)

    def close(self) -> None:
        for item in reversed(self.items):
            self.stop(item)


@dataclass
class Net:
    world: str
    a: str
    b: str

    def cut(self, side: str) -> None:
        """Take the world's end of the veth to zf-a ("a") or zf-b ("b") down."""
        _ip("-n", self.world, "link", "set", f"to-{side}", "down")


@pytest.fixture
def net() -> Iterator[Net]:
    if os.geteuid() != 0:
        pytest.skip("needs root: creates network namespaces (ip netns)")
    if shutil.which("ip") is None:
        pytest.skip("needs iproute2's `ip` (apt-get install -y iproute2)")
    tag = f"{os.getpid()}-{next(_seq)}"
    n = Net(f"zf-world-{tag}", f"zf-a-{tag}", f"zf-b-{tag}")
    created: list[str] = []
    try:
        try:
            _ip("netns", "add", n.world)
        except (subprocess.CalledProcessError, OSError) as e:
            err = getattr(e, "stderr", "") or e
            pytest.skip(f"`ip netns add` failed (no CAP_SYS_ADMIN/NET_ADMIN?): {err}")
        created.append(n.world)
        for ns in (n.a, n.b):
            _ip("netns", "add", ns)
            created.append(ns)
        for ns in created:
            _ip("-n", ns, "link", "set", "lo", "up")
        w = n.world
        _ip("-n", w, "link", "add", "br0", "type", "bridge")
        _ip("-n", w, "addr", "add", f"{WORLD_IP}/24", "dev", "br0")
        _ip("-n", w, "link", "set", "br0", "up")
        for side, ns, addr in (("a", n.a, A_IP), ("b", n.b, B_IP)):
            # both ends created straight inside their namespaces: nothing ever
            # appears in the machine's own namespace, so parallel runs never collide
            _ip(
                *("link", "add", f"to-{side}", "netns", w, "type", "veth"),
                *("peer", "name", "eth0", "netns", ns),
            )
            _ip("-n", w, "link", "set", f"to-{side}", "master", "br0")
            _ip("-n", w, "link", "set", f"to-{side}", "up")
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
        yield n
    finally:
        for ns in reversed(created):  # deleting a namespace deletes its veth ends
            with contextlib.suppress(subprocess.SubprocessError, OSError):
                _ip("netns", "del", ns)


@pytest.fixture
def procs(net: Net, tmp_path: Path) -> Iterator[Procs]:
    """Depends on net: its processes are stopped before the namespaces go."""
    logs = tmp_path / "logs"
    logs.mkdir()
    p = Procs(logs)
    try:
        yield p
    finally:
        p.close()


def _scenario(tmp_path: Path, duration: float) -> Path:
    """6 robots on a 4 m ring (>= 4 m apart) around a leader moving along +x at
    0.2 m/s, each starting 1.5 m behind and 0.5 m beside its place."""
    raw = small_raw(n=6, duration=duration, dt=DT)
    disp = parse_scenario(raw).displacements
    del raw["robots"]["random_poses"]
    raw["robots"]["poses"] = [[float(d[0]) - 1.5, float(d[1]) + 0.5, 0.0] for d in disp]
    path = tmp_path / "six.toml"
    path.write_text(tomli_w.dumps(raw))
    return path


def _zenoh_cfg(tmp_path: Path) -> Path:
    """Every process's Zenoh config: a short lease, multicast scouting off (with
    -c/--config the file decides scouting, and Zenoh's own default is on)."""
    path = tmp_path / "zenoh.json5"
    path.write_text(
        "{\n"
        f"  transport: {{ link: {{ tx: {{ lease: {LEASE_MS}, keep_alive: {KEEP_ALIVE} }} }} }},\n"
        "  scouting: { multicast: { enabled: false } },\n"
        "}\n"
    )
    return path


@dataclass
class Session:
    world: Launched
    a: list[Launched]  # what runs on zf-a: one `zenform agents`, or one process per agent
    b: list[Launched]
    out: Path


def _start(
    net: Net, procs: Procs, tmp_path: Path, remote: str = "agents", duration: float = DURATION
) -> Session:
    """zenform run in zf-world (robots 0-1), robots 2-3 on zf-a and 4-5 on zf-b.

    remote "agents": `zenform agents --robots ...` on each host (as documented);
    "agent-drop": one `zenform agent --robot i` per robot with the realtime
    publication settings `zenform run` gives its own agents (drop, batched).
    """
    sc, cfg = _scenario(tmp_path, duration), _zenoh_cfg(tmp_path)
    out = tmp_path / "run"
    namespace = f"zenform/mh-{os.getpid()}-{next(_seq)}"
    common = ["--namespace", namespace, "--config", str(cfg)]
    world = procs.start(
        "world",
        net.world,
        [
            *("run", str(sc), "--out", str(out), "--run-mode", "realtime"),
            *("--listen", f"tcp/{WORLD_IP}:{PORT}", "--allow-open", "--robots", "0-1"),
            *("--watchdog", str(WATCHDOG), "--start-timeout", "60"),
            *("--quiet", "--no-rerun", "--no-report", *common),
        ],
    )
    connect = ["--connect", f"tcp/{WORLD_IP}:{PORT}"]
    hosts: dict[str, list[Launched]] = {"a": [], "b": []}
    for side, netns, robots in (("a", net.a, (2, 3)), ("b", net.b, (4, 5))):
        if remote == "agents":
            ids = f"{robots[0]}-{robots[-1]}"
            args = ["agents", str(sc), *connect, "--robots", ids, "--run-mode", "realtime", *common]
            hosts[side].append(
                procs.start(f"host-{side}", netns, [*args, "--log-dir", str(procs.logs)])
            )
            continue
        for i in robots:
            args = ["agent", str(sc), "--robot", str(i), "--mode", "client", *connect]
            args += ["--congestion", "drop", "--batch", *common]
            hosts[side].append(procs.start(f"host-{side}-agent-{i}", netns, args))
    return Session(world, hosts["a"], hosts["b"], out)


def _wait(item: Launched, timeout: float, procs: Procs) -> int:
    try:
        return item.proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{item.name} did not finish in {timeout:.0f} s\n{procs.logs_text()}")


def _final_errors(out: Path) -> np.ndarray:
    tr, _ = load_record(out)
    sc = load_scenario(out / "scenario.toml")
    live = tr.leader[-1, :2] + sc.displacements
    return np.hypot(*(live - tr.pose[-1, :, :2]).T)


def _run_started_wall(out: Path, world: Launched, procs: Procs, timeout: float) -> float:
    """Wall time of the run's t = 0 (run_started's wall + the start delay)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for e in read_events(out):
            if e["kind"] == "run_started":
                assert e["alive"] == list(range(6)), e  # every host's robots were there
                return float(e["wall"]) + 0.5  # RunSettings.start_delay
        if world.proc.poll() is not None:
            break
        time.sleep(0.2)
    pytest.fail(f"the run did not start within {timeout:.0f} s\n{procs.logs_text()}")


# ------------------------------------------------------------------ tests


def test_three_hosts_run_to_convergence(net: Net, procs: Procs, tmp_path: Path) -> None:
    s = _start(net, procs, tmp_path)
    t0 = time.monotonic()
    assert _wait(s.world, RUN_TIMEOUT, procs) == 0, procs.logs_text()
    # worldsim's stop reached the other hosts: their agents ended on their own
    for item in (*s.a, *s.b):
        assert _wait(item, 20.0, procs) == 0, procs.logs_text()
    print(f"multi-host run: {time.monotonic() - t0:.1f} s wall")

    m = json.loads((s.out / "metrics.json").read_text())
    assert m["collisions"] == 0, m
    assert m["watchdog_stops"] == 0, m
    err = _final_errors(s.out)
    assert np.all(err < 0.15), err
    tr, _ = load_record(s.out)
    assert tr.t[-1] >= DURATION - 2 * DT
    assert np.all(np.any(tr.v != 0.0, axis=0)), "every robot was commanded"
    # no host lost its session during the run (agents leave once it has ended)
    lost = [e for e in read_events(s.out) if e["kind"] == "agent_lost" and e["t"] < DURATION]
    assert not lost, lost


# `zenform agents --run-mode realtime` publishes as `zenform run`'s own realtime
# agents do (congestion DROP, batched). With BLOCK (lockstep's setting) a dead
# host's link stalls the router's forwarding at once (zenoh issue #1876), which
# is why realtime runs must never use it.
# When the lease finally drops the dead host's sessions, routing at times stalls
# for up to ~10 s (5 of 13 runs): the connected robots are watchdog-stopped, then
# recover (with a lease shorter than the stall, the connected hosts lose their
# sessions too: seen in CI with a 3 s lease). Likely cause: zenoh opens TCP links
# with SO_LINGER = 10 s (compiled-in TCP_LINGER_TIMEOUT), and close() of a socket
# with unacknowledged data blocks that long. Tolerated here, bounded: robots
# stopped then must recover.
MAX_STALL = 12.0  # s


def _wait_run_watching(s: Session, procs: Procs, t_cut: float, timeout: float) -> int:
    """Wait for `zenform run` to end; fail at once if worldsim's watchdog stops a
    robot of a still connected host (zf-world's 0-1, zf-a's 2-3) while the cut-off
    host is unreachable but not yet dropped by the lease (the rest must carry on)."""
    deadline = time.monotonic() + timeout
    while s.world.proc.poll() is None:
        events = read_events(s.out)
        lost = [e["t"] for e in events if e["kind"] == "agent_lost" and e["robot"] >= 4]
        stalled = [
            e
            for e in events
            if e["kind"] == "watchdog_stop"
            and e["robot"] < 4
            and e["t"] >= t_cut
            and (not lost or e["t"] < min(lost))
        ]
        if stalled:
            pytest.fail(f"robots of connected hosts were stopped: {stalled}\n{procs.logs_text()}")
        if time.monotonic() > deadline:
            pytest.fail(f"the run did not finish in {timeout:.0f} s\n{procs.logs_text()}")
        time.sleep(0.25)
    return s.world.proc.returncode


def _longest_stop(tr: Trajectory, robots: list[int], after: float) -> float:
    """Longest time (s) during which all the given robots stood still (v = w = 0)."""
    still = ((tr.v[:, robots] == 0) & (tr.w[:, robots] == 0)).all(axis=1) & (tr.t > after)
    best = run = 0
    for x in still:
        run = run + 1 if x else 0
        best = max(best, run)
    return best * DT


@pytest.mark.parametrize(
    "remote",
    [
        "agents",
        "agent-drop",
    ],
)
def test_host_cut_off_is_stopped_the_rest_carries_on(
    net: Net, procs: Procs, tmp_path: Path, remote: str
) -> None:
    s = _start(net, procs, tmp_path, remote, CUT_DURATION)
    wall0 = _run_started_wall(s.out, s.world, procs, timeout=70.0)
    deadline = time.monotonic() + 30.0
    while not list((s.out / "record").glob("chunk-*.npz")) or time.time() < wall0 + CUT_AT:
        assert time.monotonic() < deadline, procs.logs_text()
        assert s.world.proc.poll() is None, procs.logs_text()
        time.sleep(0.05)
    net.cut("b")
    t_cut = time.time() - wall0  # s of simulation time (speed 1)

    assert _wait_run_watching(s, procs, t_cut, RUN_TIMEOUT) == 0, procs.logs_text()
    for item in s.a:  # zf-a heard worldsim's stop: its agents ended on their own
        assert _wait(item, 20.0, procs) == 0, procs.logs_text()
    for item in s.b:  # zf-b never hears it: its agents run on, cut off
        assert item.proc.poll() is None, procs.logs_text()
        procs.stop(item)

    events = read_events(s.out)
    tr, _ = load_record(s.out)
    stall = _longest_stop(tr, [0, 1, 2, 3], t_cut)
    print(f"\ncut at t={t_cut:.2f} s, longest stop of robots 0-3 after it {stall:.2f} s;")
    print([e for e in events if e["kind"] != "collision"])
    m = json.loads((s.out / "metrics.json").read_text())
    assert m["collisions"] == 0, m
    stops: dict[int, float] = {}  # robot -> first watchdog stop after the cut
    for e in events:
        if e["kind"] == "watchdog_stop" and e["t"] >= t_cut:
            stops.setdefault(e["robot"], e["t"])
    # the cut-off robots: stopped by worldsim's watchdog right after the cut
    for i in (4, 5):
        assert i in stops and stops[i] <= t_cut + WATCHDOG + 1.0, (stops, t_cut)
    # the router dropped zf-b's sessions after the lease: worldsim saw them go
    lost = {
        e["robot"]: e["t"] for e in events if e["kind"] == "agent_lost" and e["t"] < CUT_DURATION
    }
    assert set(lost) == {4, 5}, lost
    assert all(t_cut <= t <= t_cut + LOST_WITHIN for t in lost.values()), lost
    assert stall <= MAX_STALL, stall

    assert tr.t[-1] >= CUT_DURATION - 2 * DT
    for i in (4, 5):
        after = tr.t >= stops[i]
        assert np.all(tr.v[after, i] == 0.0) and np.all(tr.w[after, i] == 0.0)
        assert np.ptp(tr.pose[after, i, 0]) == 0.0  # it stays where it stopped
        assert np.any(tr.v[tr.t < t_cut, i] != 0.0)  # it had been driving
    err = _final_errors(s.out)
    assert np.all(err[:4] < 0.15), err  # zf-world's and zf-a's robots converge
    assert np.all(err[4:] > 0.5), err  # the stopped ones fell behind the formation
