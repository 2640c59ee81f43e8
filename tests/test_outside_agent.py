"""examples/outside_agent.py (plain zenoh-python + msgpack) drives a robot of a real run."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from launch.main import dropped_line, results_line
from tests.conftest import ROOT, finish_run, launch_run, small_raw
from zenform.law.simulate import Trajectory
from zenform.outputs.executables import rerun_executable
from zenform.transport.zenoh_bus import loopback_endpoint

pytestmark = pytest.mark.zenoh
AGENT = ROOT / "examples" / "outside_agent.py"


def test_the_example_imports_no_zenform():
    text = AGENT.read_text()
    assert "zenform" not in {
        w.split(".")[0]
        for line in text.splitlines()
        if line.startswith(("import", "from"))
        for w in line.split()[1:2]
    }


def _outside_run(tmp_path: Path, mode: str) -> tuple[Path, str]:
    raw = small_raw(n=3, duration=1.5, dt=0.05)
    scenario = tmp_path / "s.toml"
    scenario.write_text(tomli_w.dumps(raw))
    out, endpoint, namespace = tmp_path / "out", loopback_endpoint(), f"zenform/outside-{mode}"
    flags = ["--listen", endpoint, "--namespace", namespace, "--no-rerun", "--no-report"]
    run = launch_run(
        [str(scenario), "--out", str(out), "--run-mode", mode, "--robots", "0-1", *flags]
    )
    # robot 2's place in the ring (radius 4, 3 robots, the first at angle 0)
    dx, dy = 4.0 * math.cos(4 * math.pi / 3), 4.0 * math.sin(4 * math.pi / 3)
    where = ["--connect", endpoint, "--namespace", namespace, "--robot", "2"]
    where += ["--realtime"] if mode == "realtime" else []
    agent = subprocess.Popen(
        [sys.executable, str(AGENT), *where, "--dx", repr(dx), "--dy", repr(dy)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        rc, text = finish_run(run, timeout=120)
        try:
            agent_out, _ = agent.communicate(timeout=20)  # it leaves on the stop message
        except subprocess.TimeoutExpired:
            os.killpg(agent.pid, signal.SIGKILL)
            agent_out, _ = agent.communicate(timeout=10)
            pytest.fail(f"the outside agent did not leave on stop:\n{agent_out.decode()}")
    finally:
        for p in (run, agent):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)
    assert rc == 0, text[-3000:]
    assert agent.returncode == 0, agent_out.decode()[-3000:]
    return out, text


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_outside_agent_drives_robot_2(tmp_path, mode):
    out, text = _outside_run(tmp_path, mode)
    assert "died" not in text, text[-3000:]
    tr = Trajectory.load(out / "trajectory.npz")
    moved = float(np.hypot(*(tr.pose[-1, 2, :2] - tr.pose[0, 2, :2])))
    assert moved > 0.05, f"robot 2 moved {moved} m"
    lat = json.loads((out / "latency.json").read_text())
    assert lat["worldsim_dropped"].get("kind", 0) == 0
    assert lat["agents"]["2"]["summary_received"], "the outside agent's summary"
    if mode == "lockstep":
        assert lat["step_timeouts"] == 0
        # worldsim heard a command of every step from robot 2 (it waited for none)
        assert lat["agents"]["2"]["sense_act_ms"]["count"] >= tr.pose.shape[0] - 1


def test_dropped_line_names_reasons_and_agents(tmp_path):
    f = tmp_path / "latency.json"
    f.write_text(json.dumps({"worldsim_dropped": {}, "agents": {"0": {"dropped_messages": 0}}}))
    assert dropped_line(f) is None
    lat = {
        "worldsim_dropped": {"stale": 2, "kind": 1},
        "agents": {"0": {"dropped_messages": None}, "10": {"dropped_messages": 4}},
    }
    f.write_text(json.dumps(lat))
    assert dropped_line(f) == "dropped messages: 7 (kind: 1, stale: 2, agent 10: 4)"
    lat["agents"]["2"] = {"dropped_messages": 16, "drops": {"kind": 8, "id_mismatch": 8}}
    f.write_text(json.dumps(lat))
    assert dropped_line(f) == (
        "dropped messages: 23 (kind: 1, stale: 2, agent 2: 16 (id_mismatch 8, kind 8), agent 10: 4)"
    )
    assert dropped_line(tmp_path / "missing.json") is None


def test_the_results_line_names_only_the_files_the_run_wrote(tmp_path):
    (tmp_path / "latency.json").write_text("{}")
    assert results_line(tmp_path) == f"results in [bold]{tmp_path}[/bold] (latency.json)"
    (tmp_path / "run.rrd").write_bytes(b"")
    (tmp_path / "report.png").write_bytes(b"")
    line = results_line(tmp_path)
    rerun = rerun_executable()  # the venv's: works without activating it
    assert f"(report.png, run.rrd, latency.json; open the recording with: {rerun} " in line
