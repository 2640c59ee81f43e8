"""One path for run settings: `zenform run`'s flags reach every process.

The launcher resolves RunSettings once from its flags and hands them to
worldsim; worldsim sends every field in its start message; the leader and
each agent run with what it carries, and each says so in its log
(logs/<process>.log). One real run over Zenoh with every setting away from its
default, then one test per setting and per process.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
import tomli_w

from tests.conftest import finish_run, launch_run, small_raw
from zenform.config.scenario import parse_scenario
from zenform.config.settings import (
    BOUNDS,
    MAX_WALL0_SKEW,
    RunSettings,
    agent_control_rate,
    parse_start,
    run_control_rate,
)

# flag -> (RunSettings field, value given, value every process must run with)
FLAGS: dict[str, tuple[str, str, Any]] = {
    "--run-mode": ("mode", "lockstep", "lockstep"),
    "--speed": ("speed", "2.5", 2.5),
    "--control-rate": ("control_rate", "50", 50.0),
    "--watchdog": ("watchdog", "0.7", 0.7),
    "--step-timeout": ("step_timeout", "3.5", 3.5),
    "--start-timeout": ("start_timeout", "45", 45.0),
    "--gather": ("gather", "0.3", 0.3),
}
PROCESSES = ("leader", "agent-0", "agent-1")


def test_every_flag_is_away_from_its_default() -> None:
    d = RunSettings()
    assert all(getattr(d, f) != v for f, _, v in FLAGS.values() if f != "mode")


@pytest.fixture(scope="module")
def run_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("settings")
    sc = tmp / "s.toml"
    sc.write_text(tomli_w.dumps(small_raw(n=2, duration=0.2)))
    args = [str(sc), "--out", str(tmp / "run"), "--quiet", "--no-rerun", "--no-report"]
    for flag, (_, value, _) in FLAGS.items():
        args += [flag, value]
    code, out = finish_run(launch_run(args), 120)
    assert code == 0, out
    seen: dict[str, dict[str, Any]] = {}
    for name in PROCESSES:
        text = (tmp / "run" / "logs" / f"{name}.log").read_text()
        m = re.search(r"run settings (\{.*\})", text)
        assert m, f"{name} logged no run settings:\n{text}"
        seen[name] = json.loads(m.group(1))
    seen["worldsim"] = json.loads((tmp / "run" / "latency.json").read_text())["settings"]
    return seen


@pytest.mark.zenoh
@pytest.mark.parametrize("flag", FLAGS)
@pytest.mark.parametrize("process", ("worldsim", *PROCESSES))
def test_the_setting_reaches_every_process(
    run_logs: dict[str, dict[str, Any]], flag: str, process: str
) -> None:
    field, _, want = FLAGS[flag]
    assert run_logs[process][field] == want


def test_the_start_message_carries_every_field_and_nothing_is_guessed() -> None:
    s = RunSettings(mode="realtime", speed=3.0, control_rate=20.0, step_timeout=9.0)
    got, wall0 = parse_start({**s.to_params(), "wall0": 12.5})
    assert (got, wall0) == (s, 12.5)
    params = s.to_params()
    for key in params:
        partial = {k: v for k, v in params.items() if k != key}
        with pytest.raises(ValueError, match=key):
            parse_start({**partial, "wall0": 1.0})
    for bad in ({"speed": "x"}, {"speed": -1.0}, {"mode": "fast"}, {"wall0": "x"}, {"wall0": None}):
        with pytest.raises(ValueError):
            parse_start({**params, "wall0": 1.0, **bad})


def test_one_resolution_of_the_control_rate() -> None:
    raw = small_raw(n=3)
    raw["runtime"] = {"control_rate": 40, "agents": {"2": {"control_rate": 10}}}
    sc = parse_scenario(raw)
    plain = parse_scenario(small_raw(n=3))
    assert run_control_rate(plain, RunSettings()) == pytest.approx(1 / plain.dt)
    assert run_control_rate(sc, RunSettings()) == 40.0  # the scenario's
    assert run_control_rate(sc, RunSettings(control_rate=25.0)) == 25.0  # the flag wins
    assert agent_control_rate(sc, RunSettings(control_rate=25.0), 0) == 25.0
    assert agent_control_rate(sc, RunSettings(control_rate=25.0), 2) == 10.0  # its own


def test_a_bad_flag_is_named_before_any_process_starts(tmp_path: Path) -> None:
    sc = tmp_path / "s.toml"
    sc.write_text(tomli_w.dumps(small_raw(n=2, duration=0.2)))
    for flag, value in (("--speed", "-1"), ("--speed", "nan"), ("--watchdog", "0")):
        code, out = finish_run(launch_run([str(sc), "--out", str(tmp_path / "r"), flag, value]), 60)
        assert code == 2, out
        assert flag in out and value in out, out
        assert not (tmp_path / "r" / "logs").exists()  # nothing was started


def test_a_setting_the_run_mode_does_not_use_is_warned_of() -> None:
    """`--speed 3` in lockstep was recorded in latency.json and did nothing, unsaid."""
    from launch.main import unused_settings

    lockstep = RunSettings(mode="lockstep", speed=3.0, gather=0.3, step_timeout=5.0, watchdog=2.0)
    # the watchdog acts in lockstep too, counting steps of simulation time
    assert [w.split(":")[0] for w in unused_settings(lockstep)] == ["--speed 3", "--gather 0.3"]
    said = unused_settings(RunSettings(mode="realtime", speed=3.0, step_timeout=5.0))
    assert said == [
        "--step-timeout 5: a realtime run waits for no step (--watchdog); it does nothing here"
    ]
    assert unused_settings(RunSettings(mode="realtime")) == unused_settings(RunSettings()) == []


@pytest.mark.parametrize("name", sorted(BOUNDS))
def test_each_setting_is_taken_at_its_bounds_and_refused_beyond(name: str) -> None:
    """The start message carries them: a forged one's speed of 1e308 (within
    the wire's bound at 1e9) overflowed every node's first step."""
    lo, hi = BOUNDS[name]
    for ok in (lo, hi):
        assert getattr(RunSettings(**{name: ok}), name) == ok
    for bad in (lo * 0.999, hi * 1.001):
        with pytest.raises(ValueError, match=f"{name} = .*: expected a number in"):
            RunSettings(**{name: bad})


def test_a_start_whose_wall0_is_far_from_the_receivers_clock_is_refused() -> None:
    params = {**RunSettings().to_params(), "wall0": 1e9}
    assert parse_start(params, now=1e9 + MAX_WALL0_SKEW)[1] == 1e9
    with pytest.raises(ValueError, match=r"wall0 = 1000000000\.0: expected within"):
        parse_start(params, now=1e9 + 1.001 * MAX_WALL0_SKEW)
    assert parse_start(params)[1] == 1e9  # no clock given: any finite wall0
