"""The launcher's children: their environment and their scheduling priority."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from launch.cli import build_parser
from launch.proc import NODE_NICE, Child, child_env
from zenform.transport.zenoh_bus import ONE_THREAD_RUNTIME, ZENOH_RUNTIME_ENV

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


def test_node_processes_get_one_zenoh_runtime_thread_unless_the_user_chose(monkeypatch):
    monkeypatch.delenv(ZENOH_RUNTIME_ENV, raising=False)
    assert child_env()[ZENOH_RUNTIME_ENV] == ONE_THREAD_RUNTIME
    monkeypatch.setenv(ZENOH_RUNTIME_ENV, "(app: (worker_threads: 2))")
    assert child_env()[ZENOH_RUNTIME_ENV] == "(app: (worker_threads: 2))"


def test_a_child_runs_at_the_nice_it_asks_for(tmp_path):
    base = os.getpriority(os.PRIO_PROCESS, 0)
    lower = min(19, base + 3)  # lowering one's priority needs no privilege
    got, group = _report(tmp_path, lower)
    assert got == lower
    assert group in ("-", str(lower))  # its own session's autogroup too, where there is one


def test_without_a_nice_a_child_runs_as_the_launcher(tmp_path):
    got, _ = _report(tmp_path, 0)
    assert got == os.getpriority(os.PRIO_PROCESS, 0)


@pytest.mark.skipif(os.geteuid() != 0, reason="raising a priority needs root or CAP_SYS_NICE")
def test_a_node_child_runs_ahead_of_the_machines_other_work(tmp_path):
    got, group = _report(tmp_path, NODE_NICE)
    assert got == NODE_NICE and group in ("-", str(NODE_NICE))
    c = Child("probe", [sys.executable, "-c", "import time; time.sleep(5)"], nice=NODE_NICE)
    try:
        assert c.priority_taken()
    finally:
        c.proc.kill()
        c.proc.wait(timeout=10)


@pytest.mark.parametrize("bad", ["abc", "30", "-21", "1.5"])
def test_a_bad_nice_is_refused_quoting_it(bad, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "x.toml", "--nice", bad])
    err = capsys.readouterr().err
    assert bad in err and "expected an integer from -20 to 19" in err


def test_run_and_agents_default_to_the_node_priority():
    p = build_parser()
    assert p.parse_args(["run", "x.toml"]).nice == NODE_NICE
    args = ["agents", "x.toml", "-e", "tcp/127.0.0.1:7447", "--robots", "0-1", "--nice", "0"]
    assert p.parse_args(args).nice == 0
