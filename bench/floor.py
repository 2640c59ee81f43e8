"""The floor: zenform's realtime message pattern with a minimal agent, no zenform at all.

What a bare zenoh-python program costs on this machine for the same traffic as
`zenform run` in realtime, so zenform's own runtime can be measured side by side
against it: whatever zenform spends above the floor is zenform's, not Zenoh's
(or Python's). It imports only the stdlib, zenoh, msgpack and the launcher's
stdlib-only launch/proc.py in the measured processes (numpy and rich only in
the parent, for the summary), never `zenform`.

Processes, each its own OS process in its own session (process group):

* router: a zenoh router on tcp/127.0.0.1:<free port>, multicast scouting off;
  everyone else is a client of it;
* world: at `hz` (phase 0 of the period) publishes every robot's odometry
  ``[1, 8, i, k, t, t_wall, x, y, theta]`` on ``<ns>/robot/<i>/odom`` and takes
  the commands on ``<ns>/robot/*/cmd``: sense→act latency = arrival wall time of
  a command − the t_wall of the odometry it answered;
* agent i (n of them): ticks at ``wall0 + k·P + (0.15 + 0.5·i/n)·P`` (zenform's
  phase schedule, P = 1/hz), drains the inputs its subscriber callbacks queued,
  decodes them, and publishes its pose ``[1, 1, i, k, t, t_wall, x, y, theta]``
  and a command ``[1, 2, i, k, t, t_wall, v, w, t_sense_wall]``. Agents sit still
  on the paper's settled ring (neighbours ≈ 2.1 m apart).

Pose routing, as in zenform:

* all-to-all (default): ``<ns>/robot/<i>/pose``, every agent subscribes to
  ``<ns>/robot/*/pose`` and ignores its own;
* ``--interest``: zenform's keys (docs/interest.md), ``<ns>/cell/<cx>/<cy>/robot/<i>/pose``
  with (cx, cy) = floor(p/cell), and an agent subscribes to
  ``<ns>/cell/<cx>/<cy>/robot/*/pose`` for every cell that comes within `reach` of
  itself (zenform's defaults: cell 1.6 m, reach R + margin = 3.2 m).

Agents act on their own timer (the phase schedule above), or with
``--odom-trigger`` as soon as their odometry arrives (zenform's
``[runtime] trigger = "odom"``).

Publications use congestion control DROP without express (Zenoh may batch), as
zenform does in realtime. The world and the agents run as zenform's node
processes do in realtime: one Zenoh runtime thread (ZENOH_RUNTIME, unless it
is set already) and nice -10 where allowed (`--nice`, `--default-runtime`;
the launcher's own stdlib-only launch/proc.py sets the priority); the router,
like zenform's launcher, runs as started. Every process is started, waits
until all are connected (a ready file each), then gets the shared start wall
time wall0 = now + warm-up on its stdin and exits by itself at wall0 +
duration (+ a short tail so the parent samples /proc while everyone is still
alive).

Run (from the repository root; keep it short on a shared 2-core machine):

    .venv/bin/python bench/floor.py --n 15 --hz 100 --duration 10
    .venv/bin/python bench/floor.py --n 15 --hz 100 --duration 10 --interest
    .venv/bin/python bench/floor.py --n 15 --hz 100 --duration 10 --both
    .venv/bin/python bench/floor.py ... --no-rust-backtrace   # RUST_BACKTRACE unset
    .venv/bin/python bench/floor.py ... --nice 0 --default-runtime  # as started

or from Python (bench/ is not a package; put it on sys.path):

    sys.path.insert(0, "bench"); import floor
    row = floor.run_floor(15, 100.0, 10.0, interest=False)
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from launch.proc import NODE_NICE, raise_priority

AGENT_PHASE = 0.15  # zenform's RunSettings.agent_phase: agents tick after the world...
AGENT_SPREAD = 0.5  # ...spread over half a period, so they do not all wake at once
LATENCY_SKIP = 0.5  # s of latencies dropped at the window's start (loops settling)
TAIL = 0.3  # s every process runs past the window, so the parent samples it alive
WARMUP = 2.0  # s between "everyone connected" and wall0 (declarations propagate)
# the message type field: pose and command as in zenform's wire; zenform sends
# odometry as a Pose (kind 1) on its own key, the floor tags it 8 so that the
# lockstep agent's one subscriber tells it apart (the same size on the wire)
KIND_POSE, KIND_CMD, KIND_ODOM = 1, 2, 8
KIND_LEADER, KIND_CLOCK = 3, 4
CLK_TCK = os.sysconf("SC_CLK_TCK")
# The Zenoh runtime zenform's node processes run with, copied because the floor
# never imports zenform: zenform/transport/zenoh_bus.py ONE_THREAD_RUNTIME
# (tests/test_floor_env.py keeps the copy equal).
ONE_THREAD_RUNTIME = (
    "(rx: (handover: app), tx: (handover: app), net: (handover: app), acc: (handover: app))"
)
FIELDS = (
    "p50_ms",
    "p99_ms",
    "max_ms",
    "missed_pct",
    "cpu_total_pct",
    "rss_agent_mb_median",
    "rss_agent_mb_max",
    "poses_per_agent_tick",
    "msgs_per_s",
)


# ----------------------------------------------------------------------------- geometry


def ring_radius(n: int) -> float:
    """The paper's settled formation: a ring, neighbours ≥ ~2.1 m apart, at least 5 m."""
    return max(5.0, n * 2.1 / (2.0 * math.pi))


def position(i: int, n: int) -> tuple[float, float, float]:
    """(x, y, theta) of robot i on the ring, heading along the tangent."""
    a = 2.0 * math.pi * i / n
    r = ring_radius(n)
    return r * math.cos(a), r * math.sin(a), a + math.pi / 2.0


def cell_of(x: float, y: float, cell: float) -> tuple[int, int]:
    return math.floor(x / cell), math.floor(y / cell)


def cells_in_reach(x: float, y: float, cell: float, reach: float) -> list[tuple[int, int]]:
    """Cells whose square has a point within `reach` of (x, y): the closest point of
    the square to the centre is the centre clamped into the square."""
    out = []
    for cx in range(math.floor((x - reach) / cell), math.floor((x + reach) / cell) + 1):
        for cy in range(math.floor((y - reach) / cell), math.floor((y + reach) / cell) + 1):
            px = min(max(x, cx * cell), (cx + 1) * cell)
            py = min(max(y, cy * cell), (cy + 1) * cell)
            if math.hypot(px - x, py - y) <= reach:
                out.append((cx, cy))
    return out


# ----------------------------------------------------------------------------- children


def _client_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    # zenform's realtime settings: drop rather than block on congestion, and let
    # Zenoh batch (express=False), see launch/main.py's `batch` for realtime
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.DROP, express=False
    )


def _ready(dir_: Path, name: str) -> None:
    """Tell the parent this process is connected and declared (an atomic file)."""
    tmp = dir_ / f".{name}.tmp"
    tmp.write_text("ok")
    tmp.rename(dir_ / f"ready-{name}")


def _wait_go(timeout: float) -> float:
    """Block until the parent writes wall0 on stdin; exit if it never does or died
    (EOF), so no child outlives a crashed parent for long."""
    r, _, _ = select.select([sys.stdin], [], [], timeout)
    line = sys.stdin.readline() if r else ""
    if not line.strip():
        sys.exit(3)
    return float(line)


def _write_json(path: Path, obj: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj))
    tmp.rename(path)


def _sleep_until(t: float) -> None:
    dt = t - time.time()
    if dt > 0:
        time.sleep(dt)


class Schedule:
    """zenform's runloop.serve on a wall-clock, drift-free schedule: deadline_k =
    t0 + k·P; a tick whose work ends after the next deadline, or that is skipped
    because the loop fell whole periods behind, is a missed deadline."""

    def __init__(self, t0: float, period: float) -> None:
        self.t0, self.p, self.k = t0, period, 0
        self.missed = 0

    def next(self) -> float:
        """Sleep until the next deadline (skipping whole late periods); return it."""
        deadline = self.t0 + self.k * self.p
        _sleep_until(deadline)
        late = time.time() - deadline
        if late > self.p:
            skipped = int(late / self.p)
            self.missed += skipped
            self.k += skipped
            deadline = self.t0 + self.k * self.p
        return deadline

    def done(self, deadline: float, counted: bool) -> None:
        if counted and time.time() > deadline + self.p:
            self.missed += 1
        self.k += 1


def role_router(a: argparse.Namespace) -> None:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps([a.endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf):
        _ready(a.dir, "router")
        wall0 = _wait_go(a.go_timeout)
        # outlive the others a little so their last messages and closes go through
        _sleep_until(wall0 + a.duration + TAIL + 1.0)


def role_world(a: argparse.Namespace) -> None:
    n, period = a.n, 1.0 / a.hz
    inbox: deque[tuple[bytes, float]] = deque()

    def on_cmd(sample: zenoh.Sample) -> None:
        # stamp on arrival, like zenform's Inbox: a robot base latches on receipt
        inbox.append((sample.payload.to_bytes(), time.time()))

    with zenoh.open(_client_config(a.endpoint)) as session:
        pubs = [_publisher(session, f"{a.ns}/robot/{i}/odom") for i in range(n)]
        poses = [position(i, n) for i in range(n)]
        sub = session.declare_subscriber(f"{a.ns}/robot/*/cmd", on_cmd)
        _ready(a.dir, "world")
        wall0 = _wait_go(a.go_timeout)
        stop = wall0 + a.duration
        lat_from = wall0 + LATENCY_SKIP
        sched = Schedule(wall0, period)
        lat_ms: list[float] = []
        ticks = cmds = 0
        while True:
            deadline = sched.next()
            if deadline >= stop + TAIL:
                break
            counted = deadline < stop
            while inbox:
                raw, arrived = inbox.popleft()
                msg = msgpack.unpackb(raw)
                ts = msg[8]
                if counted:
                    cmds += 1
                # 0: the agent had no odometry yet (zenform's convention)
                if ts > 0.0 and lat_from <= ts < stop:
                    lat_ms.append((arrived - ts) * 1e3)
            k = sched.k
            for i, pub in enumerate(pubs):
                x, y, th = poses[i]
                pub.put(msgpack.packb([1, KIND_ODOM, i, k, k * period, time.time(), x, y, th]))
            ticks += counted
            sched.done(deadline, counted)
        sub.undeclare()
        _write_json(
            a.dir / "world.json",
            {"ticks": ticks, "missed": sched.missed, "cmds": cmds, "lat_ms": lat_ms},
        )


def role_agent(a: argparse.Namespace) -> None:
    i, n, period = a.i, a.n, 1.0 / a.hz
    x, y, th = position(i, n)
    inbox: deque[bytes] = deque()

    woken = threading.Event()

    def on_input(sample: zenoh.Sample) -> None:
        # deque.append is atomic: the agent's own thread drains it at its tick
        inbox.append(sample.payload.to_bytes())

    def on_odom(sample: zenoh.Sample) -> None:
        inbox.append(sample.payload.to_bytes())
        woken.set()  # odometry-triggered: the agent acts on its arrival

    with zenoh.open(_client_config(a.endpoint)) as session:
        odom_cb = on_odom if a.odom_trigger else on_input
        subs = [session.declare_subscriber(f"{a.ns}/robot/{i}/odom", odom_cb)]
        if a.interest:
            cx, cy = cell_of(x, y, a.cell)
            pose_key = f"{a.ns}/cell/{cx}/{cy}/robot/{i}/pose"
            for ccx, ccy in cells_in_reach(x, y, a.cell, a.reach):
                subs.append(
                    session.declare_subscriber(f"{a.ns}/cell/{ccx}/{ccy}/robot/*/pose", on_input)
                )
        else:
            pose_key = f"{a.ns}/robot/{i}/pose"
            subs.append(session.declare_subscriber(f"{a.ns}/robot/*/pose", on_input))
        pose_pub = _publisher(session, pose_key)
        cmd_pub = _publisher(session, f"{a.ns}/robot/{i}/cmd")
        _ready(a.dir, f"agent-{i}")
        wall0 = _wait_go(a.go_timeout)
        stop = wall0 + a.duration
        sched = Schedule(wall0 + (AGENT_PHASE + AGENT_SPREAD * i / n) * period, period)
        ticks = neighbour_poses = all_poses = odoms = 0
        odom_k, t_sense_wall = -1, 0.0
        acted, missed_odom = -1, 0

        def drain(odom_k: int, t_sense: float) -> tuple[int, int, int, int, float]:
            """Decode what arrived: (neighbour poses, all poses, odometries, newest
            odometry step held, its t_wall)."""
            n_nb = n_all = n_odom = 0
            while inbox:
                msg = msgpack.unpackb(inbox.popleft())
                if msg[1] == KIND_POSE:
                    n_all += 1
                    n_nb += msg[2] != i
                elif msg[1] == KIND_ODOM:
                    n_odom += 1
                    if msg[3] > odom_k:  # the latest odometry held
                        odom_k, t_sense = msg[3], msg[5]
            return n_nb, n_all, n_odom, odom_k, t_sense

        while a.odom_trigger:
            woken.wait(0.05)
            woken.clear()
            now = time.time()
            if now >= stop + TAIL:
                break
            counted = now < stop
            n_nb, n_all, n_odom, odom_k, t_sense_wall = drain(odom_k, t_sense_wall)
            if counted:
                neighbour_poses += n_nb
                all_poses += n_all
                odoms += n_odom
            if odom_k <= acted:
                continue
            if acted >= 0 and counted:
                missed_odom += odom_k - acted - 1  # odometry never acted on
            acted, t = odom_k, odom_k * period
            pose_pub.put(msgpack.packb([1, KIND_POSE, i, odom_k, t, time.time(), x, y, th]))
            cmd = [1, KIND_CMD, i, odom_k, t, time.time(), 0.0, 0.0, t_sense_wall]
            cmd_pub.put(msgpack.packb(cmd))
            ticks += counted
        sched.missed += missed_odom
        while not a.odom_trigger:
            deadline = sched.next()
            # the window is in world time: tick k belongs to period [wall0 + kP, ...)
            tick_start = wall0 + sched.k * period
            if tick_start >= stop + TAIL:
                break
            counted = tick_start < stop
            n_nb, n_all, n_odom, odom_k, t_sense_wall = drain(odom_k, t_sense_wall)
            k = sched.k
            t = k * period
            pose_pub.put(msgpack.packb([1, KIND_POSE, i, k, t, time.time(), x, y, th]))
            cmd_pub.put(msgpack.packb([1, KIND_CMD, i, k, t, time.time(), 0.0, 0.0, t_sense_wall]))
            if counted:
                ticks += 1
                neighbour_poses += n_nb
                all_poses += n_all
                odoms += n_odom
            sched.done(deadline, counted)
        for s in subs:
            s.undeclare()
        _write_json(
            a.dir / f"agent-{i}.json",
            {
                "ticks": ticks,
                "missed": sched.missed,
                "neighbour_poses": neighbour_poses,
                "all_poses": all_poses,
                "odoms": odoms,
                "subscriptions": len(subs) - 1,
            },
        )


# ----------------------------------------------------------------------------- lockstep


def _lockstep_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    # zenform's lockstep settings (launch/main.py): lossless, and sent at once
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, express=True
    )


def wait_set(i: int, n: int, interest: bool, reach: float) -> list[int]:
    """The robots whose step-k pose agent i waits for: every other robot, or with
    interest those within `reach` on the (static) ring, as zenform's _wait_set."""
    xi, yi, _ = position(i, n)
    out = []
    for j in range(n):
        xj, yj, _ = position(j, n)
        if j != i and (not interest or math.hypot(xj - xi, yj - yi) < reach):
            out.append(j)
    return out


def role_world_lockstep(a: argparse.Namespace) -> None:
    """Step k: every robot's odometry and the clock out; step k + 1 once every
    command and the leader's state of step k are in (zenform's _lockstep_advance)."""
    n, dt = a.n, 1.0 / a.hz
    lock = threading.Lock()
    got: dict[int, int] = {}  # step → commands and leader states in
    advanced = threading.Event()
    state = {"k": 0, "stop": math.inf, "steps": 0, "t_first": 0.0, "t_last": 0.0}

    with zenoh.open(_client_config(a.endpoint)) as session:
        pubs = [_lockstep_publisher(session, f"{a.ns}/robot/{i}/odom") for i in range(n)]
        clock_pub = _lockstep_publisher(session, f"{a.ns}/world/clock")
        poses = [position(i, n) for i in range(n)]

        def publish(k: int) -> None:
            now = time.time()
            for i, pub in enumerate(pubs):
                x, y, th = poses[i]
                pub.put(msgpack.packb([1, KIND_ODOM, i, k, k * dt, now, x, y, th]))
            clock_pub.put(msgpack.packb([1, KIND_CLOCK, -1, k, k * dt, now, True]))

        def on_in(sample: zenoh.Sample) -> None:
            msg = msgpack.unpackb(sample.payload.to_bytes())
            with lock:
                k = state["k"]
                if msg[3] != k:
                    return
                got[k] = got.get(k, 0) + 1
                if got[k] < n + 1:  # n commands and the leader's state
                    return
                del got[k]
                now = time.time()
                if now >= state["stop"]:
                    advanced.set()
                    return
                if state["steps"] == 0:
                    state["t_first"] = now
                state["steps"] += 1
                state["t_last"] = now
                state["k"] = k + 1
                publish(k + 1)

        subs = [
            session.declare_subscriber(f"{a.ns}/robot/*/cmd", on_in),
            session.declare_subscriber(f"{a.ns}/leader/state", on_in),
        ]
        _ready(a.dir, "world")
        wall0 = _wait_go(a.go_timeout)
        state["stop"] = wall0 + a.duration
        _sleep_until(wall0)
        with lock:
            publish(0)
        advanced.wait(a.duration + TAIL)
        _sleep_until(wall0 + a.duration + TAIL)
        for s in subs:
            s.undeclare()
        span = state["t_last"] - state["t_first"]
        _write_json(
            a.dir / "world.json",
            {"steps": state["steps"], "span": span, "ticks": state["steps"], "missed": 0},
        )


def role_leader_lockstep(a: argparse.Namespace) -> None:
    """On the clock of step k, the leader's state of step k (zenform's leader node)."""
    dt = 1.0 / a.hz
    with zenoh.open(_client_config(a.endpoint)) as session:
        pub = _lockstep_publisher(session, f"{a.ns}/leader/state")

        def on_clock(sample: zenoh.Sample) -> None:
            k = msgpack.unpackb(sample.payload.to_bytes())[3]
            pub.put(msgpack.packb([1, KIND_LEADER, -1, k, k * dt, time.time(), 0.0, 0.0, 0.0]))

        sub = session.declare_subscriber(f"{a.ns}/world/clock", on_clock)
        _ready(a.dir, "leader")
        wall0 = _wait_go(a.go_timeout)
        _sleep_until(wall0 + a.duration + TAIL)
        sub.undeclare()


def role_agent_lockstep(a: argparse.Namespace) -> None:
    """On odometry k: the own pose of step k out; once the waited-for neighbours'
    poses and the leader's state of step k are in, the command of step k out.

    Where the work runs: as zenform's nodes, in the agent's own thread, woken by
    the subscriber callbacks through an Event (the default); or with
    `--in-callback` in the callback itself, no thread hop."""
    i, n, dt = a.i, a.n, 1.0 / a.hz
    x, y, th = position(i, n)
    waited = set(wait_set(i, n, a.interest, a.reach))
    need = len(waited) + 1  # the neighbours' poses and the leader's state
    lock = threading.Lock()
    inbox: deque[bytes] = deque()
    woken = threading.Event()
    heard: dict[int, int] = {}  # step → poses and leader states of that step in
    st = {"odom": -1, "done": -1, "t_sense": 0.0, "steps": 0, "poses": 0}

    with zenoh.open(_client_config(a.endpoint)) as session:
        cx, cy = cell_of(x, y, a.cell)
        pose_key = (
            f"{a.ns}/cell/{cx}/{cy}/robot/{i}/pose" if a.interest else f"{a.ns}/robot/{i}/pose"
        )
        pose_pub = _lockstep_publisher(session, pose_key)
        cmd_pub = _lockstep_publisher(session, f"{a.ns}/robot/{i}/cmd")

        def handle(raw: bytes) -> None:
            msg = msgpack.unpackb(raw)
            kind, k = msg[1], msg[3]
            if kind == KIND_ODOM:
                st["odom"], st["t_sense"] = k, msg[5]
                pose_pub.put(msgpack.packb([1, KIND_POSE, i, k, k * dt, time.time(), x, y, th]))
            elif kind == KIND_POSE:
                if msg[2] == i:
                    return
                st["poses"] += 1
                if msg[2] in waited:
                    heard[k] = heard.get(k, 0) + 1
            elif kind == KIND_LEADER:
                heard[k] = heard.get(k, 0) + 1
            k = st["odom"]
            if k > st["done"] and heard.get(k, 0) >= need:
                del heard[k]
                st["done"] = k
                st["steps"] += 1
                cmd = [1, KIND_CMD, i, k, k * dt, time.time(), 0.0, 0.0, st["t_sense"]]
                cmd_pub.put(msgpack.packb(cmd))

        def on_in(sample: zenoh.Sample) -> None:
            if a.in_callback:
                with lock:
                    handle(sample.payload.to_bytes())
            else:
                inbox.append(sample.payload.to_bytes())
                woken.set()

        keys = [f"{a.ns}/robot/{i}/odom", f"{a.ns}/leader/state"]
        if a.interest:
            keys += [
                f"{a.ns}/cell/{ccx}/{ccy}/robot/*/pose"
                for ccx, ccy in cells_in_reach(x, y, a.cell, a.reach)
            ]
        else:
            keys.append(f"{a.ns}/robot/*/pose")
        subs = [session.declare_subscriber(key, on_in) for key in keys]
        _ready(a.dir, f"agent-{i}")
        wall0 = _wait_go(a.go_timeout)
        end = wall0 + a.duration + TAIL
        while time.time() < end:
            if a.in_callback:
                time.sleep(0.05)
                continue
            woken.wait(0.05)
            woken.clear()
            while inbox:
                handle(inbox.popleft())
        for s in subs:
            s.undeclare()
        _write_json(
            a.dir / f"agent-{i}.json",
            {
                "ticks": st["steps"],
                "missed": 0,
                "neighbour_poses": st["poses"],
                "all_poses": st["poses"],
                "odoms": st["steps"],
                "subscriptions": len(subs) - 2,
                "waited": len(waited),
            },
        )


# ----------------------------------------------------------------------------- parent


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cpu_ticks(pid: int) -> int | None:
    """utime + stime (all threads) of pid in clock ticks; None if it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = stat[stat.rindex(")") + 2 :].split()  # the name may hold spaces
    return int(rest[11]) + int(rest[12])  # fields 14 and 15 of proc(5)


def _rss_mb(pid: int) -> float | None:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    for ln in status.splitlines():
        if ln.startswith("VmRSS:"):
            return int(ln.split()[1]) / 1024.0
    return None


def _tail(path: Path, n: int = 1500) -> str:
    with contextlib.suppress(OSError):
        return path.read_text(errors="replace")[-n:]
    return ""


def child_env(env: dict[str, str] | None, rust_backtrace: bool | None = None) -> dict[str, str]:
    """The children's environment: `env` (default: ours) with single-threaded BLAS;
    rust_backtrace False unsets RUST_BACKTRACE, True sets it to 1, None keeps it."""
    out = dict(os.environ if env is None else env)
    out["OPENBLAS_NUM_THREADS"] = "1"
    if rust_backtrace is False:
        out.pop("RUST_BACKTRACE", None)
    elif rust_backtrace is True:
        out["RUST_BACKTRACE"] = "1"
    return out


def node_env(env: dict[str, str], one_thread: bool) -> dict[str, str]:
    """The world's and the agents' environment: `env`, and with `one_thread` one Zenoh
    runtime thread unless ZENOH_RUNTIME is set already (as zenform's nodes)."""
    out = dict(env)
    if one_thread:
        out.setdefault("ZENOH_RUNTIME", ONE_THREAD_RUNTIME)
    return out


def set_priority(nice: int) -> Callable[[], None] | None:
    """A preexec_fn running the child at `nice` as the launcher runs its nodes
    (launch/proc.py's raise_priority); without the right to, it runs as started."""
    return functools.partial(raise_priority, nice) if nice else None


def run_floor(
    n: int,
    hz: float,
    duration: float,
    interest: bool,
    *,
    cell: float = 1.6,
    reach: float = 3.2,
    env: dict[str, str] | None = None,
    odom_trigger: bool = False,
    nice: int = NODE_NICE,
    one_thread: bool = True,
    lockstep: bool = False,
    in_callback: bool = False,
) -> dict[str, float]:
    """One floor run: router, world and n agents for `duration` s at `hz`; the world
    and the agents at `nice` and, with `one_thread`, one Zenoh runtime thread each.

    Returns p50_ms / p99_ms / max_ms (sense→act), missed_pct (% of agent ticks),
    cpu_total_pct (all processes incl. the router, % of one core), rss_agent_mb_median
    / _max, poses_per_agent_tick (neighbour poses), msgs_per_s (pose deliveries incl.
    an agent's own echo, per s), and details (see the end of this function).
    With `lockstep`, the world steps as fast as the commands come back (zenform's
    lockstep; a leader process too) and steps_per_s is the row's figure; with
    `in_callback` the lockstep agents work in their subscriber callbacks.
    """
    import numpy as np  # the parent only: the measured processes stay minimal

    if n < 1 or hz <= 0 or duration <= LATENCY_SKIP:
        raise ValueError(f"n = {n}, hz = {hz}, duration = {duration}: out of range")
    cenv = child_env(env)
    nenv = node_env(cenv, one_thread)
    ns = f"floor/{uuid.uuid4().hex[:12]}"
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    ready_timeout = 15.0 + 0.5 * n  # 2 cores: n Python processes start one after another
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs: list[Any] = []
    with tempfile.TemporaryDirectory(prefix="floor-") as tmp:
        dir_ = Path(tmp)
        common = [
            "--dir", str(dir_), "--endpoint", endpoint, "--ns", ns, "--n", str(n),
            "--hz", str(hz), "--duration", str(duration), "--cell", str(cell),
            "--reach", str(reach), "--go-timeout", str(ready_timeout + 10.0),
        ]  # fmt: skip

        def start(name: str, extra: list[str]) -> None:
            log = open(dir_ / f"{name}.log", "wb")  # noqa: SIM115 (closed in finally)
            logs.append(log)
            node = name != "router"
            procs[name] = subprocess.Popen(
                [sys.executable, str(Path(__file__).resolve()), *common, *extra],
                stdin=subprocess.PIPE,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=nenv if node else cenv,
                start_new_session=True,  # own process group: killed as one below
                preexec_fn=set_priority(nice) if node else None,  # after the setsid
            )

        def wait_ready(names: list[str], until: float) -> None:
            while not all((dir_ / f"ready-{m}").exists() for m in names):
                for m in names:
                    rc = procs[m].poll()
                    if rc is not None:
                        raise RuntimeError(f"{m} exited ({rc}):\n{_tail(dir_ / f'{m}.log')}")
                if time.time() > until:
                    raise TimeoutError(f"not ready after {ready_timeout:.0f} s")
                time.sleep(0.02)

        try:
            until = time.time() + ready_timeout
            start("router", ["--role", "router"])
            wait_ready(["router"], until)  # clients fail at once without their router
            ls = "-lockstep" if lockstep else ""
            start("world", ["--role", f"world{ls}"])
            if lockstep:
                start("leader", ["--role", "leader-lockstep"])
            agents = [f"agent-{i}" for i in range(n)]
            for i in range(n):
                flags = ["--interest"] * interest + ["--odom-trigger"] * odom_trigger
                flags += ["--in-callback"] * in_callback
                start(agents[i], ["--role", f"agent{ls}", "--i", str(i), *flags])
            wait_ready(list(procs), until)
            world_nice = os.getpriority(os.PRIO_PROCESS, procs["world"].pid)

            wall0 = time.time() + WARMUP
            for p in procs.values():
                assert p.stdin is not None
                p.stdin.write(f"{wall0!r}\n".encode())
                p.stdin.close()
            stop = wall0 + duration
            _sleep_until(wall0)
            w0 = time.time()
            cpu0 = {m: _cpu_ticks(p.pid) for m, p in procs.items()}
            _sleep_until(stop)
            w1 = time.time()
            cpu1 = {m: _cpu_ticks(p.pid) for m, p in procs.items()}
            rss = [r for m in agents if (r := _rss_mb(procs[m].pid)) is not None]

            for p in procs.values():
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=max(0.1, stop + TAIL + 5.0 - time.time()))
            results: dict[str, dict[str, Any]] = {}
            for m in ["world", *agents]:
                f = dir_ / f"{m}.json"
                if not f.exists():
                    raise RuntimeError(f"{m} wrote no result:\n{_tail(dir_ / f'{m}.log')}")
                results[m] = json.loads(f.read_text())
        finally:
            for p in procs.values():
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGKILL)  # our own group, started above
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=2.0)
            for log in logs:
                log.close()

    cpu_pct: dict[str, float] = {}
    for m in procs:
        c0, c1 = cpu0.get(m), cpu1.get(m)
        if c0 is not None and c1 is not None:
            cpu_pct[m] = 100.0 * (c1 - c0) / CLK_TCK / (w1 - w0)
    lat = np.asarray(results["world"].get("lat_ms", []), dtype=float)  # none in lockstep
    ag = [results[m] for m in agents]
    ticks = sum(r["ticks"] for r in ag)
    nan = float("nan")

    def q(p: float) -> float:
        return float(np.percentile(lat, p)) if lat.size else nan

    def med(xs: list[float]) -> float:
        return float(np.median(xs)) if xs else nan

    return {
        "p50_ms": q(50),
        "p99_ms": q(99),
        "max_ms": float(lat.max()) if lat.size else nan,
        "missed_pct": 100.0 * sum(r["missed"] for r in ag) / max(1, ticks),
        "cpu_total_pct": sum(cpu_pct.values()),
        "rss_agent_mb_median": med(rss),
        "rss_agent_mb_max": max(rss) if rss else nan,
        "poses_per_agent_tick": sum(r["neighbour_poses"] for r in ag) / max(1, ticks),
        "msgs_per_s": sum(r["all_poses"] for r in ag) / duration,
        # details
        "n": float(n),
        "hz": float(hz),
        "duration_s": float(duration),
        "interest": float(interest),
        "world_nice": float(world_nice),  # the priority the world runs at (asked: nice)
        "one_thread_runtime": float(nenv.get("ZENOH_RUNTIME") == ONE_THREAD_RUNTIME),
        "latency_samples": float(lat.size),
        "agent_ticks": float(ticks),
        "world_missed_pct": 100.0 * results["world"]["missed"] / max(1, results["world"]["ticks"]),
        "odom_per_agent_tick": sum(r["odoms"] for r in ag) / max(1, ticks),
        "cmds_per_s": results["world"].get("cmds", 0) / duration,
        "pose_subscriptions_mean": sum(r["subscriptions"] for r in ag) / n,
        "cpu_router_pct": cpu_pct.get("router", nan),
        "cpu_world_pct": cpu_pct.get("world", nan),
        "cpu_agent_pct_median": med([v for m, v in cpu_pct.items() if m.startswith("agent-")]),
        "rust_backtrace": float(bool(cenv.get("RUST_BACKTRACE", "0") not in ("", "0"))),
        "lockstep": float(lockstep),
        "in_callback": float(in_callback),
        # lockstep: steps over the wall time between the first and the last
        "steps_per_s": results["world"]["steps"] / results["world"]["span"]
        if lockstep and results["world"].get("span", 0.0) > 0.0
        else nan,
        "waited_per_agent": sum(r.get("waited", 0) for r in ag) / n,
    }


# ----------------------------------------------------------------------------- CLI


def print_table(rows: list[tuple[str, dict[str, float]]], rust_backtrace: str) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"floor: bare zenoh-python, RUST_BACKTRACE {rust_backtrace}")
    for col in ("case", "N", "Hz", "p50 ms", "p99 ms", "max ms", "missed %", "CPU % total"):
        t.add_column(col, justify="right")
    for col in ("RSS MB agent med (max)", "poses/agent/tick", "msgs/s", "steps/s"):
        t.add_column(col, justify="right")

    def ms(v: float) -> str:  # NaN: no latency measured (lockstep)
        return "—" if math.isnan(v) else f"{v:.2f}"

    for case, r in rows:
        t.add_row(
            case,
            f"{r['n']:.0f}",
            f"{r['hz']:g}",
            ms(r["p50_ms"]),
            ms(r["p99_ms"]),
            ms(r["max_ms"]),
            f"{r['missed_pct']:.2f}",
            f"{r['cpu_total_pct']:.0f}",
            f"{r['rss_agent_mb_median']:.1f} ({r['rss_agent_mb_max']:.1f})",
            f"{r['poses_per_agent_tick']:.2f}",
            f"{r['msgs_per_s']:.0f}",
            "—" if math.isnan(r["steps_per_s"]) else f"{r['steps_per_s']:.0f}",
        )
    # a pipe or a log file gets the whole table rather than 80 columns
    Console(width=None if sys.stdout.isatty() else 150).print(t)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    p.add_argument("--n", type=int, default=15, help="agents (default 15)")
    p.add_argument("--hz", type=float, default=100.0, help="world and agent rate (default 100)")
    p.add_argument("--duration", type=float, default=10.0, help="measured s (default 10)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--interest", action="store_true", help="spatial-interest pose keys")
    mode.add_argument("--both", action="store_true", help="all-to-all and interest, one table")
    p.add_argument("--cell", type=float, default=1.6, help="interest cell size, m (1.6)")
    p.add_argument("--reach", type=float, default=3.2, help="interest radius, m (3.2)")
    p.add_argument(
        "--odom-trigger", action="store_true", help="agents act on their odometry's arrival"
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="lockstep: the world steps once every command is in (zenform's --run-mode "
        "lockstep); the table's figure is steps/s",
    )
    p.add_argument(
        "--in-callback",
        action="store_true",
        help="lockstep agents work in their subscriber callbacks, not their own thread",
    )
    p.add_argument(
        "--no-rust-backtrace",
        action="store_true",
        help="run the children with RUST_BACKTRACE unset",
    )
    p.add_argument(
        "--nice",
        type=int,
        default=NODE_NICE,
        help=f"the world's and agents' priority (default {NODE_NICE}, as zenform's nodes)",
    )
    p.add_argument(
        "--default-runtime",
        action="store_true",
        help="the world and agents on zenoh's default runtime threads (default: one "
        "runtime thread each, as zenform's nodes)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    # the children's own arguments (internal)
    hidden = argparse.SUPPRESS
    roles = ["router", "world", "agent", "world-lockstep", "leader-lockstep", "agent-lockstep"]
    p.add_argument("--role", choices=roles, default=None, help=hidden)
    p.add_argument("--i", type=int, default=0, help=hidden)
    p.add_argument("--dir", type=Path, default=None, help=hidden)
    p.add_argument("--endpoint", default="", help=hidden)
    p.add_argument("--ns", default="", help=hidden)
    p.add_argument("--go-timeout", type=float, default=60.0, help=hidden)
    a = p.parse_args(argv)

    if a.role is not None:
        zenoh.init_log_from_env_or("error")
        run: dict[str, Callable[[argparse.Namespace], None]] = {
            "router": role_router,
            "world": role_world,
            "agent": role_agent,
            "world-lockstep": role_world_lockstep,
            "leader-lockstep": role_leader_lockstep,
            "agent-lockstep": role_agent_lockstep,
        }
        run[a.role](a)
        return 0

    env = child_env(None, rust_backtrace=False if a.no_rust_backtrace else None)
    rb = env.get("RUST_BACKTRACE")
    cases = [False, True] if a.both else [bool(a.interest)]
    rows: list[tuple[str, dict[str, float]]] = []
    for interest in cases:
        r = run_floor(
            a.n,
            a.hz,
            a.duration,
            interest,
            cell=a.cell,
            reach=a.reach,
            env=env,
            odom_trigger=a.odom_trigger,
            nice=a.nice,
            one_thread=not a.default_runtime,
            lockstep=a.lockstep,
            in_callback=a.in_callback,
        )
        trig = ", odom" if a.odom_trigger else ""
        trig += ", lockstep" if a.lockstep else ""
        trig += " in callbacks" if a.in_callback else ""
        rows.append(("interest" + trig if interest else "all-to-all" + trig, r))
    print_table(rows, f"= {rb}" if rb is not None else "unset")
    if a.json is not None:
        a.json.write_text(json.dumps([{"case": c, **r} for c, r in rows], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
