"""The launcher's children: their environment and their scheduling priority."""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import worldsim.main as worldsim_main
from launch.cli import COMMANDS, build_parser
from launch.proc import NODE_NICE, Child, autogroup_nice, may_take_nice
from tests.conftest import ROOT, pid_running
from zenform.transport.zenoh_bus import ONE_THREAD_RUNTIME, QUERYABLE_RUNTIME, ZENOH_RUNTIME_ENV

_REPORT = (
    "import os, pathlib; p = pathlib.Path('/proc/self/autogroup');"
    "print(os.getpriority(os.PRIO_PROCESS, 0), p.read_text().split()[-1] if p.exists() else '-')"
)


def _report(tmp_path: Path, nice: int) -> tuple[int, str]:
    log = tmp_path / "child.log"
    c = Child("probe", [sys.executable, "-c", _REPORT], log, nice=nice)
    assert c.proc.wait(timeout=30) == 0
    c.close_log()
    got, group = log.read_text().split()
    return int(got), group


_THREADS = """
import argparse, os, sys, time
from zenform.nodes.program import run_main
from zenform.transport import zenoh_bus as zb

def main(conf, ns):
    ep = zb.loopback_endpoint()  # two peers linked over loopback: a link's rx and tx
    a = zb.open_bus(zb.make_config("peer", listen=[ep]))
    b = zb.open_bus(zb.make_config("peer", connect=[ep]))
    got = []
    b.subscribe("probe/x", lambda k, p: got.append(p))
    a.wait_subscribers("probe/x")
    a.publish("probe/x", b"1")
    deadline = time.monotonic() + 10
    while not got and time.monotonic() < deadline:
        time.sleep(0.01)
    tasks = os.listdir("/proc/self/task")
    names = {open(f"/proc/self/task/{t}/comm").read().strip() for t in tasks}
    print(os.environ.get(zb.ZENOH_RUNTIME_ENV), got, sorted(n.split("-")[0] for n in names))
    b.close()
    a.close()
    return 0

parser = argparse.ArgumentParser()
zb.add_zenoh_args(parser)
ns = parser.parse_args([])
ns.secure = None
sys.exit(run_main(main, ns, lambda ns: "probe", runtime=sys.argv[1]))
"""


def _node_threads(env: dict[str, str], runtime: str = ONE_THREAD_RUNTIME) -> str:
    out = subprocess.run(
        [sys.executable, "-c", _THREADS, runtime],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_a_node_program_runs_zenoh_on_one_thread_unless_the_user_chose():
    env = {k: v for k, v in os.environ.items() if k != ZENOH_RUNTIME_ENV}
    got = _node_threads(env)
    assert got.startswith(ONE_THREAD_RUNTIME) and "[b'1']" in got, got  # it works...
    assert "'rx'" not in got and "'tx'" not in got, got  # ...without zenoh's rx and tx threads
    chosen = "(app: (worker_threads: 2))"
    got = _node_threads({**env, ZENOH_RUNTIME_ENV: chosen})
    assert got.startswith(chosen) and "'rx'" in got, got  # the user's choice: zenoh's own rx


def test_worldsim_sends_on_a_thread_of_its_own(monkeypatch):
    """worldsim answers queries: its link's sending (tx) keeps a runtime thread of
    its own (zenoh_bus.QUERYABLE_RUNTIME; tests/test_hostile.py's query flood),
    by `python -m worldsim` and by `zenform worldsim` alike."""
    env = {k: v for k, v in os.environ.items() if k != ZENOH_RUNTIME_ENV}
    got = _node_threads(env, QUERYABLE_RUNTIME)
    assert got.startswith(QUERYABLE_RUNTIME) and "[b'1']" in got, got
    assert "'tx'" in got and "'rx'" not in got, got
    main_py = (ROOT / "worldsim" / "__main__.py").read_text()
    assert "runtime=RUNTIME" in main_py and worldsim_main.RUNTIME == QUERYABLE_RUNTIME
    import zenform.nodes.program as program

    seen: list[str] = []
    monkeypatch.setattr(program, "run_main", lambda *a, runtime, **k: seen.append(runtime) or 0)
    for name in ("worldsim", "agent"):
        COMMANDS[name][1][1](argparse.Namespace())  # `zenform NAME`'s handler
    assert seen == [QUERYABLE_RUNTIME, ONE_THREAD_RUNTIME]


def test_a_child_runs_at_the_nice_it_asks_for(tmp_path):
    base = os.getpriority(os.PRIO_PROCESS, 0)
    lower = min(19, base + 3)  # lowering one's priority needs no privilege
    got, group = _report(tmp_path, lower)
    assert got == lower
    assert group in ("-", str(lower))  # its own session's autogroup too, where there is one


def test_without_a_nice_a_child_runs_as_the_launcher(tmp_path):
    got, _ = _report(tmp_path, 0)
    assert got == os.getpriority(os.PRIO_PROCESS, 0)


MAY_RAISE = may_take_nice(NODE_NICE)


@pytest.mark.skipif(not MAY_RAISE, reason="raising a priority needs CAP_SYS_NICE or RLIMIT_NICE")
def test_a_node_child_runs_ahead_of_the_machines_other_work(tmp_path):
    got, group = _report(tmp_path, NODE_NICE)
    assert got == NODE_NICE and group in ("-", str(NODE_NICE))
    c = Child("probe", [sys.executable, "-c", "import time; time.sleep(5)"], nice=NODE_NICE)
    try:
        assert c.priority_taken()
    finally:
        c.proc.kill()
        c.proc.wait(timeout=10)


_SIX = f"""
import sys
import time
from launch.proc import Child, autogroup_nice
cs = [Child(str(i), [sys.executable, "-c", "import time; time.sleep(20)"], nice={NODE_NICE})
      for i in range(6)]
try:
    print([autogroup_nice(c.pid) for c in cs], all(c.priority_taken() for c in cs))
finally:
    for c in cs:
        c.proc.kill()
        c.proc.wait(timeout=10)
"""


@pytest.mark.skipif(
    not MAY_RAISE or shutil.which("setpriv") is None or autogroup_nice(os.getpid()) is None,
    reason="needs CAP_SYS_NICE, setpriv and sched_autogroup",
)
def test_children_started_together_all_get_their_sessions_priority():
    # Without CAP_SYS_ADMIN Linux takes an autogroup's nice once per 100 ms across the
    # machine: a launcher with only CAP_SYS_NICE (as the README asks for) must still
    # give every node its session's priority, not only the first one started.
    cmd = ["setpriv", "--bounding-set=-sys_admin", "--inh-caps=-sys_admin"]
    out = subprocess.run(
        [*cmd, sys.executable, "-c", _SIX],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parent.parent,
        start_new_session=True,
    )
    if out.returncode != 0 and "setpriv" in out.stderr:
        pytest.skip(f"setpriv cannot drop CAP_SYS_ADMIN here: {out.stderr.strip()}")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"{[NODE_NICE] * 6} True", out.stdout


@pytest.mark.parametrize("bad", ["abc", "30", "-21", "1.5"])
def test_a_bad_nice_is_refused_quoting_it(bad, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "x.toml", "--nice", bad])
    err = capsys.readouterr().err
    assert bad in err and "expected an integer from -20 to 19" in err


def test_run_and_agents_default_to_the_node_priority_and_take_another():
    p = build_parser()
    assert p.parse_args(["run", "x.toml"]).nice == NODE_NICE
    args = ["agents", "x.toml", "-e", "tcp/127.0.0.1:7447", "--robots", "0-1", "--nice", "0"]
    assert p.parse_args(args).nice == 0


# A node that ignores its parent-death SIGTERM, as one whose stop hangs would.
_DEAF_NODE = """
import signal, time
from zenform.nodes.program import stop_on_signals
stop_on_signals(deadline=1.0)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
print("ready", flush=True)
time.sleep(60)
"""
# The launcher's part: start it with the parent-death signal, say its pid, wait.
_LAUNCHER = """
import subprocess, sys, time
from launch.proc import die_with_parent
child = subprocess.Popen([sys.executable, "-c", sys.argv[1]], preexec_fn=die_with_parent())
print(child.pid, flush=True)
time.sleep(60)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal: Linux")
def test_a_node_whose_stop_hangs_is_gone_soon_after_its_launcher_dies():
    launcher = subprocess.Popen(
        [sys.executable, "-c", _LAUNCHER, _DEAF_NODE], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    pid = 0
    try:
        assert launcher.stdout is not None
        pid = int(launcher.stdout.readline())
        assert launcher.stdout.readline().strip() == "ready"
        launcher.kill()  # SIGKILL: the node's SIGTERM comes, and is ignored
        launcher.wait(timeout=10)
        deadline = time.monotonic() + 15.0
        while pid_running(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not pid_running(pid), "the node outlived its launcher by 15 s"
    finally:
        launcher.kill()
        if pid and pid_running(pid):
            os.kill(pid, signal.SIGKILL)


def test_a_node_started_by_hand_does_not_watch_its_parent():
    from zenform.nodes.program import watch_parent

    assert not watch_parent(1.0)  # pytest was not started with a parent-death signal


# A signal that lands while the main thread holds the stop Event's lock: what a
# repeated parent-death signal did inside the handler's own stop.set() (the
# launcher's threads die one by one, and each death signals the node again).
_SIGNAL_IN_THE_LOCK = """
import signal, time
from zenform.nodes.program import stop_on_signals
stop = stop_on_signals(deadline=60.0)
with stop._cond:  # as Event.set / Event.wait hold it
    signal.raise_signal(signal.SIGTERM)
    signal.raise_signal(signal.SIGTERM)
assert stop.wait(5.0), "stop was never set"
signal.raise_signal(signal.SIGTERM)  # a repeat afterwards changes nothing
try:
    signal.raise_signal(signal.SIGINT)  # a SIGINT after the first signal exits at once
except KeyboardInterrupt:
    print("stopped", flush=True)
"""


def test_a_stop_signal_inside_the_stop_events_lock_does_not_hang():
    out = subprocess.run(
        [sys.executable, "-c", _SIGNAL_IN_THE_LOCK],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=30,
    )
    assert out.returncode == 0 and out.stdout.strip() == "stopped", out.stderr


def test_a_child_started_while_the_sweep_holds_signals_back_can_still_be_stopped(
    tmp_path: Path,
) -> None:
    """The sweep holds SIGINT and SIGTERM back around a start (launch/sweep.py,
    _signals_held); a signal mask is kept across exec, so its children could not
    be stopped at a timeout or a Ctrl-C until each child starts with none held."""
    from launch.sweep import _signals_held

    with _signals_held():
        child = Child("sleeper", [sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        status = Path(f"/proc/{child.pid}/status").read_text().splitlines()
        held = int(next(ln for ln in status if ln.startswith("SigBlk:")).split()[1], 16)
        for sig in (signal.SIGINT, signal.SIGTERM):
            assert not held & (1 << (sig - 1)), f"{sig.name} held back: SigBlk {held:x}"
        child.signal(signal.SIGTERM)
        assert child.proc.wait(timeout=30) == -signal.SIGTERM
    finally:
        child.signal(signal.SIGKILL)
        child.proc.wait(timeout=10)
