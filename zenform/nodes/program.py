"""What the node programs (agent, worldsim, leader) share: flags, bus, signals, loop.

Each program is a package with a typed `main(conf, ns)` handed a ready Zenoh
config (as zenoh-python's examples are) and an `add_args(parser)`; its
`__main__` is `sys.exit(program_main("agent", add_args, main, identity))`.
This module parses the flags every program takes, builds the config from the
Zenoh flags (and `--secure`), and runs a node's start/serve/close skeleton.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

from zenform.config.args import add_scenario_args
from zenform.config.errors import ScenarioError
from zenform.config.settings import MODES, RunSettings
from zenform.nodes.runloop import LoopStats, Served, serve
from zenform.transport.zenoh_bus import (
    ONE_THREAD_RUNTIME,
    ZenohBus,
    ZenohConfig,
    add_zenoh_args,
    config_from_args,
    use_runtime,
)

Main = Callable[[ZenohConfig, argparse.Namespace], int]


def add_secure_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--secure",
        type=Path,
        default=None,
        metavar="DIR",
        help="a dir from `zenform secure init`: TLS, credentials, ACL",
    )


def add_node_args(p: argparse.ArgumentParser) -> None:
    """Arguments every node program (agent, worldsim, leader) takes."""
    add_scenario_args(p)  # the same scenario file (and --set) for every process
    p.add_argument(
        "--namespace",
        default="zenform/default",
        help="key prefix of this run (zenform/<run-id>); runs never cross",
    )
    p.add_argument("--rerun-id", default=None, help="rerun recording id shared by the run")
    p.add_argument("--rerun-save", type=Path, default=None, help="write this process's .rrd part")
    p.add_argument("--rerun-connect", default=None, help="stream to a rerun viewer at this URL")
    p.add_argument(
        "--congestion",
        choices=["block", "drop"],
        default="block",
        help="Zenoh congestion control of puts: block (lossless, for lockstep) or "
        "drop (latest wins, for realtime)",
    )
    p.add_argument(
        "--batch",
        action="store_true",
        help="let Zenoh batch puts (≤1 ms added delay, far fewer wake-ups; "
        "the launcher uses it in realtime) instead of sending each at once",
    )
    p.add_argument(
        "--run-token",
        default=None,
        help="the run's token (the launcher draws one): worldsim puts it in its control "
        "messages, the others drop control messages without it",
    )
    add_secure_arg(p)
    p.add_argument(
        "--identity",
        default=None,
        help="this process's identity in --secure DIR (default: agent-<robot>, worldsim or leader)",
    )
    add_zenoh_args(p)


def add_run_settings_args(p: argparse.ArgumentParser) -> None:
    """The run's settings (RunSettings), as `zenform run` and worldsim take them."""
    d = RunSettings()
    p.add_argument(
        "--run-mode",
        dest="run_mode",
        choices=MODES,
        default=d.mode,
        help="the run's clock: lockstep (exact, waits for every agent) or realtime "
        "(nothing waits); -m/--mode, where a program has it, is Zenoh's session mode",
    )
    p.add_argument(
        "--speed", type=float, default=d.speed, help="sim seconds per wall second (realtime)"
    )
    p.add_argument(
        "--control-rate",
        type=float,
        default=None,
        help="agent control rate in Hz of sim time (default [runtime].control_rate, else 1/dt)",
    )
    p.add_argument(
        "--watchdog",
        type=float,
        default=d.watchdog,
        help="stop a robot whose commands stop for this many wall seconds",
    )
    p.add_argument(
        "--step-timeout",
        type=float,
        default=d.step_timeout,
        help="lockstep: wall seconds to wait for a live agent",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        default=d.start_timeout,
        help="wall seconds worldsim waits for every agent to come alive",
    )
    p.add_argument(
        "--gather",
        type=float,
        default=d.gather,
        help="realtime, odometry-triggered agents: wait at most this fraction of a period "
        "after the odometry for the step's leader state and expected neighbour poses "
        f"(default {d.gather:g}: act at once)",
    )


def settings_from_args(ns: argparse.Namespace) -> RunSettings:
    """The run's settings from its flags; a bad value is a ScenarioError naming the flag."""
    try:
        return RunSettings(
            mode=ns.run_mode,
            speed=ns.speed,
            control_rate=ns.control_rate,
            watchdog=ns.watchdog,
            step_timeout=ns.step_timeout,
            start_timeout=ns.start_timeout,
            gather=ns.gather,
        )
    except ValueError as exc:
        raise ScenarioError(f"--{str(exc).replace('_', '-')}") from None


def parse_robots(text: str, n: int) -> list[int]:
    """ "0-7,9" → [0, ..., 7, 9]; every id must be < n (ScenarioError otherwise)."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            a, b = (int(x) for x in part.split("-", 1)) if "-" in part else (int(part),) * 2
        except ValueError:
            raise ScenarioError(f'--robots "{text}": expected ids like 0-7,9') from None
        if a > b:
            raise ScenarioError(
                f'--robots "{text}": {part} is empty; expected low-high, low <= high'
            )
        out.extend(range(a, b + 1))
    bad = [i for i in out if not 0 <= i < n]
    if bad or not out:
        raise ScenarioError(f'--robots "{text}": expected ids in 0..{n - 1}')
    return sorted(set(out))


# How long a node may take to stop after its launcher died (worldsim's stop grace,
# 20 s, plus writing its results) before it exits regardless (watch_parent).
STOP_DEADLINE = 30.0
_PR_GET_PDEATHSIG = 2


def stop_on_signals(deadline: float = STOP_DEADLINE) -> threading.Event:
    """An Event set by SIGINT or SIGTERM (a second SIGINT exits at once); and,
    in a process started with a parent-death signal, watch_parent(deadline).

    The handler takes no lock: it runs in the main thread between two bytecodes,
    also inside an earlier call of itself or inside the Event's own methods
    (the launcher's stop.wait()), where Event.set would wait forever for the
    lock its own thread holds. A SIGKILLed launcher's parent-death signal
    comes once per launcher thread that dies (the kernel hands the child to
    the next live one and signals it again), and such a repeat deadlocked
    nodes that way (tests/test_launch_proc.py). So the handler only writes to
    a pipe, and a thread sets the Event."""
    stop = threading.Event()
    seen: list[int] = []  # list.append takes no lock
    r, w = os.pipe()
    os.set_blocking(w, False)

    def handler(signum: int, frame: object) -> None:
        if seen and signum == signal.SIGINT:
            raise KeyboardInterrupt
        seen.append(signum)
        with contextlib.suppress(OSError):  # full: a byte is waiting already
            os.write(w, b"s")

    def waker() -> None:
        os.read(r, 1)
        stop.set()

    threading.Thread(target=waker, name="stop-signal", daemon=True).start()
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    watch_parent(deadline)
    return stop


def watch_parent(deadline: float) -> bool:
    """A node the launcher started with a parent-death signal (launch/proc.py)
    is gone within `deadline` s of the launcher's death, even if its orderly stop
    hangs: a backstop. The hang CI saw (a SIGKILLed launcher's children still in
    a futex 40 s on, tests/test_hardening.py) was the stop handler waiting for a
    lock its own thread held, fixed in stop_on_signals; this covers whatever
    else could hang a stop, such as a Python call that never returns to the
    interpreter. A thread sees the parent change and ends the process then;
    what worldsim recorded is on disk (`zenform report` rebuilds the results).
    Returns whether it watches (Linux, signal set)."""
    if not sys.platform.startswith("linux"):
        return False
    sig = ctypes.c_int(0)
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    if prctl(_PR_GET_PDEATHSIG, ctypes.byref(sig), 0, 0, 0) != 0 or sig.value == 0:
        return False  # started by hand or by docker: its parent is not a launcher
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        time.sleep(deadline)
        os.write(2, f"still stopping {deadline:g} s after the launcher died: exit\n".encode())
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    return True


def node_config(ns: argparse.Namespace, identity: str) -> ZenohConfig:
    """The Zenoh config of a node process: its flags, plus --secure's settings."""
    extra = None
    if ns.secure is not None:
        from zenform.transport.security import secure_overrides

        extra = secure_overrides(ns.secure, ns.identity or identity, "client")
    return config_from_args(ns, extra)


def open_node_bus(
    ns: argparse.Namespace, conf: ZenohConfig, connect_timeout: float = 60.0
) -> ZenohBus:
    """The ZenohBus of a node process, as its flags say; OpenError (one line of
    error, run_main) where nothing answered in `connect_timeout` s."""
    from zenform.transport.zenoh_bus import OpenError, open_bus

    try:
        return open_bus(
            conf, congestion=ns.congestion, express=not ns.batch, connect_timeout=connect_timeout
        )
    except OpenError as exc:
        where = " ".join(ns.connect or ()) or "the configured endpoints"
        raise OpenError(
            f"could not open a Zenoh session to {where}: {exc}; expected the run's router "
            "listening there (zenform run or zenform router) and a config it accepts"
        ) from None


def open_viz(ns: argparse.Namespace) -> Any:
    """The process's rerun logger, or None (rerun is heavy: only when asked)."""
    if not (ns.rerun_id and (ns.rerun_save or ns.rerun_connect)):
        return None
    from zenform.outputs.rerun_log import open_logger

    return open_logger(ns.rerun_id, ns.rerun_save, ns.rerun_connect)


class _Node(Served, Protocol):
    def close(self) -> None: ...


def run_node(
    node: _Node,
    bus: Any,
    stop: threading.Event,
    *,
    period: Callable[[], float | None],
    anchor: Callable[[], float],
    finished: Callable[[], bool],
    stats: LoopStats | None = None,
    on_stop: Callable[[float], None] | None = None,
    after: Callable[[], None] | None = None,
) -> int:
    """The skeleton every node program runs once its node has started: serve
    until finished or stopped, then `after()`, and close node and bus whatever happens."""
    try:
        serve(
            node,
            stop,
            period=period,
            anchor=anchor,
            finished=finished,
            stats=stats,
            on_stop=on_stop,
        )
        if after is not None:
            after()
    finally:
        node.close()
        bus.close()
    return 0


def program_main(
    prog: str,
    add_args: Callable[[argparse.ArgumentParser], None],
    main: Main,
    identity: Callable[[argparse.Namespace], str],
    argv: Sequence[str] | None = None,
    runtime: str = ONE_THREAD_RUNTIME,
) -> int:
    """`python -m <prog>`: parse the flags, build the Zenoh config, run main(conf, ns)."""
    parser = argparse.ArgumentParser(prog=prog)
    add_args(parser)
    ns = parser.parse_args(argv)
    return run_main(main, ns, identity, prog, runtime)


def _log_to_stderr() -> None:
    """The nodes' log lines (zenform.*) on stderr: the launcher keeps it in logs/."""
    log = logging.getLogger("zenform")
    if not log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)


def run_main(
    main: Main,
    ns: argparse.Namespace,
    identity: Callable[[argparse.Namespace], str],
    prog: str = "zenform",
    runtime: str = ONE_THREAD_RUNTIME,
) -> int:
    """main(conf, ns) with ordinary mistakes printed as one line, not a traceback;
    the process's Zenoh runtime is `runtime` (zenoh_bus.use_runtime)."""
    _log_to_stderr()
    use_runtime(runtime)  # one session per node process: zenoh_bus.ONE_THREAD_RUNTIME
    try:
        return main(node_config(ns, identity(ns)), ns)
    except (ScenarioError, OSError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
