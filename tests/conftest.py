"""Shared fixtures: small scenarios built in code, so tests don't depend on files."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from launch.blas import CHOSEN_VARS
from zenform.config.scenario import Scenario, parse_scenario
from zenform.transport.zenoh_bus import ZENOH_RUNTIME_ENV

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


def small_raw(
    n: int = 4,
    duration: float = 10.0,
    dt: float = 0.01,
    obstacles: list[list[float]] | None = None,
    **control: Any,
) -> dict[str, Any]:
    """A ring of n robots around a straight-moving leader, started 1-3 m off."""
    return {
        "scenario": {"name": "small", "duration": duration, "dt": dt, "seed": 3},
        "control": {"c1": 0.1, "c2": 0.5, "t_u": 1.0, "v_t": 0.01, **control},
        "leader": {"pose": [0.0, 0.0, 0.0], "segments": [{"duration": 1.0, "v": 0.2, "w": 0.0}]},
        "robots": {
            "radius": 0.3,
            "range": 1.2,
            "ring": {"radius": 4.0, "count": n},
            "random_poses": {"x": [-9.0, -3.0], "y": [-5.0, 5.0], "min_spacing": 1.5},
        },
        "obstacles": [{"position": o, "radius": 0.3, "range": 1.2} for o in (obstacles or [])],
    }


@pytest.fixture(autouse=True)
def _blas_env_restored() -> Any:
    """launch.cli.main sets the BLAS thread counts in os.environ (launch/blas.py),
    and a node program's run_main sets ZENOH_RUNTIME to one runtime thread: a
    test that calls them in-process must not hand them to later tests' children
    (a run's router of one thread stalled two lockstep runs of the suite)."""
    saved = {var: os.environ.get(var) for var in (*CHOSEN_VARS, ZENOH_RUNTIME_ENV)}
    yield
    for var, value in saved.items():
        if value is None:
            os.environ.pop(var, None)
        else:
            os.environ[var] = value


@pytest.fixture
def small() -> Scenario:
    return parse_scenario(small_raw())


def launch_run(args: list[str]) -> subprocess.Popen[bytes]:
    """`zenform run ARGS` as a child in its own process group."""
    return subprocess.Popen(
        [sys.executable, "-m", "launch.cli", "run", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def finish_run(p: subprocess.Popen[bytes], timeout: float) -> tuple[int, str]:
    """Wait for a launched run; past `timeout` s kill its group and fail."""
    try:
        out, _ = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, _ = p.communicate(timeout=10)
        pytest.fail(f"zenform run did not finish in {timeout} s:\n{out.decode()[-3000:]}")
    return p.returncode, out.decode()


def pid_running(pid: int) -> bool:
    """True while pid runs (a zombie counts as gone: it runs no code)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def general_step_only(monkeypatch: pytest.MonkeyPatch, module: Any) -> None:
    """`module` (zenform.law.simulate or .reckoning) without its fast step:
    a FreeStep that always declines, so every step takes formation_step."""

    class Declines(module.FreeStep):
        def __call__(self, *args: Any) -> bool:
            return False

    monkeypatch.setattr(module, "FreeStep", Declines)
