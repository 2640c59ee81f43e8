"""The launcher's children: OS processes in their own process groups.

The launcher (run, agents) and the sweep start every child through `Child`
and stop them by process group; the library in zenform/ starts no process.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from launch.blas import single_threaded_blas

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


# The node processes' scheduling priority in realtime runs (`--nice`): ahead of the
# machine's other work, as robot controllers run. A formation at 100 Hz keeps both
# cores of a small machine busy; at the same priority as a neighbour's busy loop its
# ticks queue behind it (docs/performance.md: one core kept busy, sense→act p99
# 311-724 ms and 0-6 collisions in 12 s at nice 0, against 39-58 ms and none at -10).
NODE_NICE = -10
_CAP_SYS_NICE = 23  # <linux/capability.h>
# Linux lets a process without CAP_SYS_ADMIN set an autogroup's nice once per 100 ms,
# machine-wide (EAGAIN otherwise): children started one after another wait their turn.
_AUTOGROUP_TRIES = 15
_AUTOGROUP_RETRY = 0.02  # s


def may_take_nice(nice: int) -> bool:
    """Whether this process may run a child at `nice`: always at or above its own
    nice; below it with CAP_SYS_NICE or an RLIMIT_NICE that reaches it (root
    without CAP_SYS_NICE, as in a default container, may not)."""
    if nice >= os.getpriority(os.PRIO_PROCESS, 0):
        return True
    with contextlib.suppress(OSError, ValueError):
        for ln in Path("/proc/self/status").read_text().splitlines():
            if ln.startswith("CapEff:") and int(ln.split()[1], 16) >> _CAP_SYS_NICE & 1:
                return True
    soft = resource.getrlimit(resource.RLIMIT_NICE)[0]
    return soft == resource.RLIM_INFINITY or 20 - soft <= nice


def autogroup_nice(pid: int) -> int | None:
    """The nice of pid's session's autogroup (None without sched_autogroup or pid)."""
    try:
        return int(Path(f"/proc/{pid}/autogroup").read_text().split()[-1])
    except (OSError, ValueError, IndexError):
        return None


def raise_priority(nice: int) -> None:
    """In a child, after its setsid: run at `nice`. Both the process's nice and its
    session's autogroup (with Linux's sched_autogroup every session competes as one
    group, whatever its processes' nice; each child has a session of its own).
    Raising needs CAP_SYS_NICE or RLIMIT_NICE; without, nothing changes."""
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    for _ in range(_AUTOGROUP_TRIES):
        try:
            fd = os.open("/proc/self/autogroup", os.O_WRONLY)
            try:
                os.write(fd, str(nice).encode())
            finally:
                os.close(fd)
            return
        except OSError as e:
            if e.errno != errno.EAGAIN:  # no autogroup here, or not allowed
                return
            time.sleep(_AUTOGROUP_RETRY)  # another session set its nice < 100 ms ago


def _unblock_signals() -> None:
    signal.pthread_sigmask(signal.SIG_SETMASK, ())


def die_with_parent(nice: int = 0) -> Callable[[], None]:
    """A preexec_fn that has Linux send the child SIGTERM when its launcher dies.

    Each child leads its own process group, so a SIGKILLed launcher (no chance to
    run stop_children) would leave them all running: the kernel's parent-death
    signal stops them instead, and SIGTERM lets worldsim write what it recorded.
    The signal follows the *thread* that started the child: the launcher and the
    sweep start children from their main thread. It can come more than once:
    when that thread is gone while others of the launcher live on, the kernel
    hands the child to one of them and signals it again when that one dies
    (zenform.nodes.program.stop_on_signals takes every repeat). A nonzero `nice`
    also sets the child's priority (raise_priority). Off Linux it only clears
    the signal mask (below).

    A child starts with no signal held back, whatever the starting thread held
    (the sweep holds SIGINT and SIGTERM around a start, launch/sweep.py): a mask
    is kept across exec, and a child holding SIGTERM back could not be stopped.
    """
    if not sys.platform.startswith("linux"):
        return _unblock_signals
    prctl = ctypes.CDLL(None, use_errno=True).prctl  # looked up here, not after fork
    parent = os.getpid()

    def preexec() -> None:
        _unblock_signals()
        prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != parent:  # the launcher died before prctl took effect
            os.kill(os.getpid(), signal.SIGTERM)
        if nice:
            raise_priority(nice)

    return preexec


# set in the launcher it re-runs in a session of its own (run_in_own_session)
OWN_SESSION_ENV = "ZENFORM_OWN_SESSION"


def in_own_session() -> bool:
    """Whether this process leads its session: its autogroup is its own, so
    raising that autogroup's nice raises nothing else (not a terminal's shell)."""
    return os.getsid(0) == os.getpid()


def run_in_own_session(argv: Sequence[str], nice: int) -> int:
    """Run `python -m launch.cli ARGV` in a session of its own at `nice`, and
    return its exit status; SIGINT and SIGTERM are passed on to it.

    The launcher hosts the run's router, which every message crosses. Left in
    the caller's session (a terminal's, make's), it runs at nice 0 while the
    nodes it routes for run at `--nice`, each in its own session: when the
    nodes keep the cores busy, the router gets what is left, and every message
    waits for it (docs/performance.md, "This round: the router's priority")."""
    env = {**os.environ, OWN_SESSION_ENV: "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "launch.cli", *argv],
        stdin=subprocess.DEVNULL,
        start_new_session=True,
        preexec_fn=die_with_parent(nice),
        env=env,
    )

    def forward(sig: int, _frame: object) -> None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(sig)

    previous = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        code = proc.wait()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    return code if code >= 0 else 128 - code


def python_module(module: str, args: Sequence[str]) -> list[str]:
    return [sys.executable, "-m", module, *args]


def child_env() -> dict[str, str]:
    """The environment of a node process: numpy's BLAS single-threaded (launch/blas.py),
    whoever started the launcher."""
    return single_threaded_blas(dict(os.environ))


class Child:
    """A child process in its own process group, stopped by its own pid/group,
    and sent SIGTERM by the kernel if its launcher dies first (die_with_parent)."""

    def __init__(
        self,
        name: str,
        argv: list[str],
        log: Path | None = None,
        env: dict[str, str] | None = None,
        mode: str = "ab",
        nice: int = 0,
    ) -> None:
        self.name = name
        self.argv = argv
        self.nice = nice  # the priority asked for (raise_priority); a restart asks again
        self.log_path = log
        self._log = open(log, mode) if log else subprocess.DEVNULL  # noqa: SIM115
        self.proc = subprocess.Popen(
            argv,
            env=env if env is not None else child_env(),
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            # preexec_fn only calls sigprocmask, prctl, getppid, kill, setpriority and
            # writes one /proc file: takes no lock a thread could hold
            preexec_fn=die_with_parent(nice),
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def priority_taken(self) -> bool:
        """Whether the child runs at the nice it asked for, its session's autogroup
        too where there is one (False: not allowed to)."""
        try:
            if os.getpriority(os.PRIO_PROCESS, self.proc.pid) != self.nice:
                return False
        except OSError:  # already gone
            return True
        return autogroup_nice(self.proc.pid) in (None, self.nice)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        """Signal the child's whole process group (also after the child itself ended:
        its group may hold stragglers)."""
        with contextlib.suppress(ProcessLookupError, PermissionError):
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
