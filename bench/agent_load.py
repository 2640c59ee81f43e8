"""What one agent process costs per control tick, and why (the profile behind
docs/performance.md).

    .venv/bin/python bench/agent_load.py [--rate 100] [--seconds 8] [--repeat 3] [--set KEY=VALUE]

Part 1 runs ONE real agent process (robot 3 of scenarios/paper.toml, realtime,
over Zenoh through an embedded router) against a synthetic world in this
process: its odometry, the leader's state and the poses of its K nearest
neighbours every period, either in one burst or spread over half the period
(as K separate agent processes deliver them). It reports the agent's CPU per
tick (/proc/<pid>/stat over --seconds).

Part 2 times the agent's own Python work per tick (poll of K + 2 messages +
control + commands) over the in-memory bus, in a hot loop and with a sleep
between ticks as a real 100 Hz loop has: the same work, only the caches
differ.

Part 3 is the machine alone: 300 reads scattered over a 9 MB heap of Python
lists, hot and after the same sleeps. What a tick costs after a sleep beyond
its hot cost is mostly this: on a shared VM the caches and TLB are cold again
after 10 ms idle.

K (--neighbours) is 14 (every other robot: all-to-all) and 3, what spatial
interest delivers to a paper agent (about 3.1 poses per agent per tick,
counted by bench/floor.py at N = 15).

Rows are medians over --repeat runs, measured one after the other in this run.
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from launch.proc import child_env  # noqa: E402
from zenform.config.args import add_set_arg  # noqa: E402
from zenform.config.scenario import Scenario, load_scenario, write_scenario  # noqa: E402
from zenform.config.settings import RunSettings  # noqa: E402
from zenform.nodes.agent import AgentNode  # noqa: E402
from zenform.transport.base import Bus  # noqa: E402
from zenform.transport.memory import InMemoryBus  # noqa: E402
from zenform.transport.wire import Control, Keys, LeaderState, Obstacles, Pose, encode  # noqa: E402
from zenform.transport.zenoh_bus import loopback_endpoint, make_config, open_bus, start_router  # noqa: E402

PAPER = ROOT / "scenarios" / "paper.toml"
ROBOT = 3
CLK_TCK = os.sysconf("SC_CLK_TCK")


def obstacles_reply(sc: Scenario) -> bytes:
    obs = tuple(
        (float(p[0]), float(p[1]), float(r), float(R))
        for p, r, R in zip(sc.obstacles, sc.obstacle_radius, sc.obstacle_range, strict=True)
    )
    return encode(Obstacles(step=0, t=0.0, obstacles=obs))


def start_message(rate: float, wall0: float) -> bytes:
    params = {**RunSettings(mode="realtime", control_rate=rate).to_params(), "wall0": wall0}
    return encode(Control(command="start", params=params))


def nearest(sc: Scenario, k: int) -> list[int]:
    """The k robots nearest robot ROBOT at the start, nearest first."""
    d = [(float(np.hypot(*(sc.poses[j][:2] - sc.poses[ROBOT][:2]))), j) for j in range(sc.n_robots)]
    return [j for _, j in sorted(d) if j != ROBOT][:k]


def feed(
    bus: Bus,
    keys: Keys,
    sc: Scenario,
    k: int,
    t0: float,
    period: float,
    spread: bool,
    others: list[int],
):
    """One period of inputs for robot ROBOT: odometry, leader, the others' poses."""
    t = k * period
    now = time.time()
    x, y = (float(c) for c in sc.poses[ROBOT][:2])
    bus.publish(
        keys.odom(ROBOT),
        encode(Pose(robot=ROBOT, step=k, t=t, x=x, y=y, theta=0.0, t_wall=now, seq=k)),
    )
    leader = LeaderState(step=k, t=t, x=0.2 * t, y=0.0, theta=0.0, v=0.2, w=0.0, t_wall=now, seq=k)
    bus.publish(keys.leader(), encode(leader))
    for n, j in enumerate(others):
        if spread:  # as separate processes do: each at its own moment
            wait = t0 + period * 0.5 * (n + 1) / len(others) - time.time()
            if wait > 0:
                time.sleep(wait)
        xj, yj = (float(c) for c in sc.poses[j][:2])
        # one pose per period on each key, numbered as zenform's senders number them
        p = Pose(robot=j, step=k, t=t, x=xj, y=yj, theta=0.0, t_wall=time.time(), seq=k)
        bus.publish(keys.pose(j), encode(p))


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def zenoh_agent_us_per_tick(
    rate: float, seconds: float, spread: bool, k_near: int, overrides: list[str]
) -> tuple[float, float]:
    """(agent CPU µs per tick, commands received per tick) for one configuration."""
    sc = load_scenario(PAPER, [f"scenario.dt={1.0 / rate}", *overrides])
    # the resolved file, as the launcher hands its agents (launch/main.py, "One scenario file")
    workdir = tempfile.TemporaryDirectory(prefix="agent-load-")
    resolved = write_scenario(sc, Path(workdir.name) / "scenario.toml")
    ep = loopback_endpoint()
    router = start_router([ep])
    bus = open_bus(make_config("client", connect=[ep]), express=False)
    keys = Keys(f"zenform/agent-load-{os.getpid()}")
    reply = obstacles_reply(sc)
    others = nearest(sc, k_near)
    bus.queryable(keys.obstacles(), lambda key, req: reply)
    cmds: list[float] = []
    bus.subscribe(keys.cmd(ROBOT), lambda key, payload: cmds.append(time.time()))
    env = child_env()
    argv = [
        sys.executable,
        "-m",
        "agent",
        str(resolved),
        "--namespace",
        keys.namespace,
        "--mode",
        "client",
        "--connect",
        ep,
        "--robot",
        str(ROBOT),
        "--batch",
        "--congestion",
        "drop",
    ]
    proc = subprocess.Popen(
        argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 30
        while not bus.has_subscribers(keys.control()):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("the agent did not come up")
            time.sleep(0.05)
        time.sleep(0.5)
        period = 1.0 / rate
        wall0 = time.time() + 0.3
        bus.publish(keys.control(), start_message(rate, wall0))
        k, c0 = 0, None
        t_meas = wall0 + 1.0  # let it settle first
        while True:
            t_k = wall0 + k * period
            if (d := t_k - time.time()) > 0:
                time.sleep(d)
            now = time.time()
            if c0 is None and now >= t_meas:
                c0 = (cpu_seconds(proc.pid), now, len(cmds))
            if c0 is not None and now >= t_meas + seconds:
                c1 = (cpu_seconds(proc.pid), now, len(cmds))
                break
            feed(bus, keys, sc, k, t_k, period, spread, others)
            k += 1
        ticks = (c1[1] - c0[1]) / period
        return 1e6 * (c1[0] - c0[0]) / ticks, (c1[2] - c0[2]) / ticks
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        bus.close()
        router.close()
        workdir.cleanup()


def python_us_per_tick(sleep: float, k_near: int, overrides: list[str], ticks: int = 500) -> float:
    """The agent's Python work per tick (thread CPU), on the in-memory bus."""
    sc = load_scenario(PAPER, overrides)
    hub = InMemoryBus.create_hub()
    world, mine = hub.client(), hub.client()
    keys = Keys("zenform/agent-load")
    reply = obstacles_reply(sc)
    world.queryable(keys.obstacles(), lambda key, req: reply)
    others = nearest(sc, k_near)
    node = AgentNode(mine, keys, sc, ROBOT, RunSettings())
    assert node.start()
    world.publish(keys.control(), start_message(1.0 / sc.dt, 1000.0))
    node.poll(1000.0)
    spent = 0.0
    for k in range(ticks):
        now = 1000.0 + k * sc.dt
        feed(world, keys, sc, k, now, sc.dt, False, others)
        if sleep:
            time.sleep(sleep)
        a = time.thread_time()
        node.poll(now)
        node.tick(now)
        spent += time.thread_time() - a
    return 1e6 * spent / ticks


def scattered_reads_us(sleep: float, reads: int = 300, rounds: int = 300) -> float:
    """Median thread CPU (µs) of `reads` random reads over a 9 MB heap of lists."""
    rng = random.Random(5)
    heap = [list(range(50)) for _ in range(20_000)]
    idx = [rng.randrange(len(heap)) for _ in range(reads)]
    spent = []
    for _ in range(rounds):
        if sleep:
            time.sleep(sleep)
        a = time.thread_time()
        s = 0
        for i in idx:
            s += heap[i][7]
        spent.append(time.thread_time() - a)
    return 1e6 * statistics.median(spent)


def neighbour_counts(text: str) -> list[int]:
    try:
        ks = [int(v) for v in text.split(",")]
    except ValueError:
        ks = []
    if not ks or any(not 0 <= k <= 14 for k in ks):
        raise argparse.ArgumentTypeError(
            f"--neighbours {text!r}: expected comma-separated counts from 0 to 14, e.g. 14,3"
        )
    return ks


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rate", type=float, default=100.0, help="control rate, Hz")
    ap.add_argument("--seconds", type=float, default=8.0, help="measured window per run, s")
    ap.add_argument("--repeat", type=int, default=3, help="runs per row (median)")
    ap.add_argument(
        "--neighbours",
        type=neighbour_counts,
        default=[14, 3],
        help="neighbour poses per tick, comma-separated (default 14,3)",
    )
    ap.add_argument(
        "--only", choices=("zenoh", "memory", "machine"), help="one part of the table only"
    )
    add_set_arg(ap, "override a value of scenarios/paper.toml, e.g. agent.predict_own=false")
    args = ap.parse_args()
    con = Console()
    if args.only in (None, "zenoh"):
        t1 = Table(title=f"one agent process, {args.rate:g} Hz (median of {args.repeat})")
        cols = ("neighbour poses", "inputs/tick", "agent CPU µs/tick", "CPU %", "commands/tick")
        for col in cols:
            t1.add_column(col, justify="right")
        for k_near in args.neighbours:
            for spread in (False, True):
                runs = [
                    zenoh_agent_us_per_tick(args.rate, args.seconds, spread, k_near, args.overrides)
                    for _ in range(args.repeat)
                ]
                us = statistics.median(r[0] for r in runs)
                cmd = statistics.median(r[1] for r in runs)
                t1.add_row(
                    f"{k_near}, " + ("spread over ½ period" if spread else "one burst"),
                    f"{k_near + 2}",
                    f"{us:.0f}",
                    f"{us * args.rate / 1e4:.1f}",
                    f"{cmd:.2f}",
                )
        con.print(t1)
    if args.only in (None, "memory"):
        t2 = Table(
            title=f"the agent's Python work per tick, in-memory bus (median of {args.repeat})"
        )
        for col in ("neighbour poses", "between ticks", "µs/tick", "× hot"):
            t2.add_column(col, justify="right")
        for k_near in args.neighbours:
            hot = statistics.median(
                python_us_per_tick(0.0, k_near, args.overrides) for _ in range(args.repeat)
            )
            for label, s in (
                ("nothing (hot loop)", 0.0),
                ("sleep 1 ms", 0.001),
                ("sleep 10 ms (100 Hz)", 0.01),
            ):
                us = (
                    hot
                    if s == 0.0
                    else statistics.median(
                        python_us_per_tick(s, k_near, args.overrides) for _ in range(args.repeat)
                    )
                )
                t2.add_row(str(k_near), label, f"{us:.0f}", f"{us / hot:.2f}")
        con.print(t2)
    if args.only in (None, "machine"):
        t3 = Table(title="the machine: 300 scattered reads of a 9 MB heap (median of 300)")
        for col in ("between reads", "µs", "× hot"):
            t3.add_column(col, justify="right")
        hot = scattered_reads_us(0.0)
        for label, s in (("nothing", 0.0), ("sleep 1 ms", 0.001), ("sleep 10 ms", 0.01)):
            us = hot if s == 0.0 else scattered_reads_us(s)
            t3.add_row(label, f"{us:.0f}", f"{us / hot:.1f}")
        con.print(t3)
    return 0


if __name__ == "__main__":
    sys.exit(main())
