"""Process plumbing shared by the zenform programs: signals, children, args.

This is the only place (with the program packages) that deals with OS
processes; the library in zenform/ stays free of it.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from zenform.node import MODES, RunSettings


def stop_on_signals() -> threading.Event:
    """An Event set by SIGINT or SIGTERM (a second SIGINT exits at once)."""
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        if stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def add_node_args(p: argparse.ArgumentParser) -> None:
    """Arguments every node program (agent, worldsim, leader) takes."""
    from zenform.cli import add_scenario_args
    from zenform.zenoh_bus import add_zenoh_args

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
        "--secure",
        type=Path,
        default=None,
        metavar="DIR",
        help="a dir from `zenform secure init`: TLS, credentials, ACL",
    )
    p.add_argument(
        "--identity",
        default=None,
        help="this process's identity in --secure DIR (default: agent-<robot>, worldsim or leader)",
    )
    add_zenoh_args(p)


def add_run_settings_args(p: argparse.ArgumentParser, mode_flag: str = "--mode") -> None:
    p.add_argument(
        mode_flag,
        dest="run_mode",
        choices=MODES,
        default="lockstep",
        help="lockstep (exact, waits for every agent) or realtime (nothing waits)",
    )
    p.add_argument(
        "--speed", type=float, default=1.0, help="sim seconds per wall second (realtime)"
    )
    p.add_argument(
        "--control-rate",
        type=float,
        default=None,
        help="agent control rate in Hz of sim time (default 1/dt)",
    )
    p.add_argument(
        "--watchdog",
        type=float,
        default=0.5,
        help="stop a robot whose commands stop for this many wall seconds",
    )
    p.add_argument(
        "--step-timeout",
        type=float,
        default=2.0,
        help="lockstep: wall seconds to wait for a live agent",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        default=60.0,
        help="wall seconds worldsim waits for every agent to come alive",
    )


def node_config(ns: argparse.Namespace, identity: str) -> object:
    """The Zenoh config of a node process: its flags, plus --secure's settings."""
    from zenform.zenoh_bus import config_from_args

    extra = None
    if ns.secure is not None:
        from zenform.security import secure_overrides

        extra = secure_overrides(ns.secure, ns.identity or identity, "client")
    return config_from_args(ns, extra)


def open_node_bus(ns: argparse.Namespace, identity: str, connect_timeout: float = 60.0) -> Any:
    """The ZenohBus of a node process, as its flags (and --secure) say."""
    from zenform.zenoh_bus import open_bus

    return open_bus(
        node_config(ns, identity),
        congestion=ns.congestion,
        express=not ns.batch,
        connect_timeout=connect_timeout,
    )


def settings_from_args(ns: argparse.Namespace) -> RunSettings:
    return RunSettings(
        mode=ns.run_mode,
        speed=ns.speed,
        control_rate=ns.control_rate,
        watchdog=ns.watchdog,
        step_timeout=ns.step_timeout,
        start_timeout=ns.start_timeout,
    )


def parse_robots(text: str, n: int) -> list[int]:
    """ "0-7,9" → [0, ..., 7, 9]; every id must be < n."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise ValueError(f"--robots {text!r}: expected ids like 0-7,9") from None
    bad = [i for i in out if not 0 <= i < n]
    if bad or not out:
        raise ValueError(f"--robots {text!r}: expected ids in 0..{n - 1}")
    return sorted(set(out))


def python_module(module: str, args: Sequence[str]) -> list[str]:
    return [sys.executable, "-m", module, *args]


def child_env() -> dict[str, str]:
    """The environment of a node process: numpy's BLAS single-threaded, since a
    node's arrays are tiny and idle BLAS threads only compete for the cores."""
    env = dict(os.environ)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    return env


class Child:
    """A child process in its own process group, stopped by its own pid/group."""

    def __init__(self, name: str, argv: list[str], log: Path | None = None) -> None:
        self.name = name
        self.argv = argv
        self._log = open(log, "ab") if log else subprocess.DEVNULL  # noqa: SIM115
        self.proc = subprocess.Popen(
            argv,
            env=child_env(),
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)

    def close_log(self) -> None:
        if self._log is not subprocess.DEVNULL:
            self._log.close()


def stop_children(children: Sequence[Child], grace: float = 5.0) -> None:
    """SIGTERM every child's group, wait up to `grace` s, then SIGKILL the rest."""
    for c in children:
        c.signal(signal.SIGTERM)
        c.signal(signal.SIGCONT)  # a stopped process must run to handle its SIGTERM
    deadline = time.monotonic() + grace

    for c in children:
        with contextlib.suppress(subprocess.TimeoutExpired):
            c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
    for c in children:
        if c.alive():
            c.signal(signal.SIGKILL)
            c.proc.wait(timeout=5)
        c.close_log()
