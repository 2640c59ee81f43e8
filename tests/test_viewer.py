"""A live viewer that cannot be shown never costs a run its results.

`zenform run --viewer` spawns rerun's viewer; where it cannot start (no
display, as on CI) or is gone by the end, the run goes on and writes its
result folder (zenform/outputs/rerun_log.py, `spawn_viewer`).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import tomli_w

from tests.conftest import ROOT, small_raw
from zenform.config.scenario import parse_scenario
from zenform.nodes.world.view import LiveView
from zenform.outputs.rerun_log import DISPLAY_VARIABLES, RerunLogger, listening
from zenform.transport.zenoh_bus import free_tcp_port


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="no display: Linux's variables")
def test_a_run_whose_viewer_cannot_start_goes_on_and_writes_its_results(tmp_path: Path) -> None:
    if listening(9876):
        pytest.skip("something listens on rerun's port 9876 already: it would be the viewer")
    f = tmp_path / "tiny.toml"
    f.write_text(tomli_w.dumps(small_raw(n=2, duration=1.0, dt=0.05)))
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if k not in DISPLAY_VARIABLES}  # as on a CI host
    argv = [sys.executable, "-m", "launch.cli", "run", str(f), "--out", str(out), "--viewer"]
    proc = subprocess.Popen(
        [*argv, "--no-report"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        said, _ = proc.communicate(timeout=180)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    text = said.decode()
    assert proc.returncode == 0, text[-3000:]
    assert "--viewer:" in text and "without a live view" in text, text[-3000:]
    # said at once, not after rerun's winit error and its waits
    assert "no display (DISPLAY, WAYLAND_DISPLAY, WAYLAND_SOCKET unset or empty)" in text
    assert "winit" not in text, text[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["samples"] == 20
    assert (out / "trajectory.npz").is_file() and (out / "run.rrd").is_file()


def test_the_live_view_closes_without_raising_when_its_viewer_is_unreachable(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A node streaming to a viewer that is not there (a wrong --rerun-connect, a
    viewer closed mid-run): rerun's flush raises at the close, after its connect
    timeout; worldsim writes its results after that close, so it must return."""
    url = f"rerun+http://127.0.0.1:{free_tcp_port()}/proxy"  # nothing listens there
    sc = parse_scenario(small_raw(n=2, duration=0.5, dt=0.05))
    view = LiveView(RerunLogger("unreachable", connect_url=url), sc)
    view.start()
    view.event(0.1, "run_started", {})
    view.close(timeout=30.0)
    assert "live view: not closed cleanly" in capsys.readouterr().err
