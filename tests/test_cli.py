import gc
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from launch.blas import BLAS_THREAD_VARS, CHOSEN_VARS, single_threaded_blas
from launch.cli import build_parser, main
from tests.conftest import ROOT, small_raw
from zenform.law.simulate import Trajectory


def _write(tmp_path, raw):
    f = tmp_path / "s.toml"
    f.write_text(tomli_w.dumps(raw))
    return f


def test_simulate_writes_the_result_folder(tmp_path):
    f = _write(tmp_path, small_raw(n=3, duration=4.0, obstacles=[[-2.0, 0.0]]))
    out = tmp_path / "out"
    assert main(["simulate", str(f), "--out", str(out), "--set", "control.c2=0.6"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"trajectory.npz", "metrics.json", "scenario.toml", "report.png"} <= names
    m = json.loads((out / "metrics.json").read_text())
    for key in (
        "collisions",
        "min_robot_distance",
        "min_obstacle_distance",
        "settle_time_s",
        "final_max_position_error",
        "last_freeze_time_s",
        "max_abs_v",
        "max_abs_w",
    ):
        assert key in m
    resolved = tomllib.loads((out / "scenario.toml").read_text())
    assert resolved["control"]["c2"] == 0.6 and len(resolved["robots"]["poses"]) == 3
    tr = Trajectory.load(out / "trajectory.npz")
    assert tr.pose.shape == (400, 3, 3)


def test_report_rebuilds_metrics_from_recorded_data(tmp_path):
    f = _write(tmp_path, small_raw(n=3, duration=3.0))
    out = tmp_path / "out"
    main(["simulate", str(f), "--out", str(out), "--no-report"])
    before = json.loads((out / "metrics.json").read_text())
    (out / "metrics.json").unlink()
    assert main(["report", str(out)]) == 0
    after = json.loads((out / "metrics.json").read_text())
    assert after == before and (out / "report.png").exists()


def test_bad_scenario_is_a_clear_error_not_a_traceback(tmp_path, capsys):
    raw = small_raw()
    raw["scenario"]["dt"] = -1
    f = _write(tmp_path, raw)
    assert main(["simulate", str(f), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "scenario.dt = -1" in err and "Traceback" not in err


@pytest.mark.parametrize("value", ["0", "-2", "two"])
def test_a_log_step_below_one_is_refused_before_the_out_folder_is_touched(tmp_path, value, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "metrics.json").write_text("{}")  # an earlier run's: --force would clear it
    f = _write(tmp_path, small_raw())
    with pytest.raises(SystemExit):
        main(["simulate", str(f), "--out", str(out), "--force", "--log-every", value])
    assert f'"{value}": expected an integer >= 1' in capsys.readouterr().err
    assert (out / "metrics.json").read_text() == "{}"


def test_parser_knows_the_subcommands():
    p = build_parser()
    ns = p.parse_args(["simulate", "x.toml", "--log-every", "5"])
    assert ns.command == "simulate" and ns.log_every == 5
    assert np.isscalar(ns.log_every)


def test_blas_is_held_to_one_thread_unless_the_user_chose():
    assert single_threaded_blas({"PATH": "/bin"}) == {
        "PATH": "/bin",
        **dict.fromkeys(BLAS_THREAD_VARS, "1"),
    }
    # a count the user set in any variable a BLAS reads (OpenBLAS would take a
    # 1 in OPENBLAS_NUM_THREADS before their OMP_NUM_THREADS or GOTO_NUM_THREADS)
    for var in CHOSEN_VARS:
        assert single_threaded_blas({var: "4"}) == {var: "4"}


# A process that runs the console script's main (a subcommand that imports numpy,
# stopped by --help) and then reports numpy's BLAS pool: the threads the process
# has (OpenBLAS starts one per further core at import), and what the
# environment handed on to its children says.
_THREADS = """
import os, sys
from launch.cli import main
try:
    main(["simulate", "--help"])
except SystemExit:
    pass
assert "numpy" in sys.modules, "simulate's arguments import numpy"
status = open("/proc/self/status").read()
threads = next(line.split()[1] for line in status.splitlines() if line.startswith("Threads:"))
print(threads, os.environ.get("OPENBLAS_NUM_THREADS"))
"""


@pytest.mark.skipif(
    not Path("/proc/self/status").exists() or len(os.sched_getaffinity(0)) < 2,
    reason="OpenBLAS starts no second thread on one CPU; the thread count is Linux's",
)
def test_the_console_script_starts_numpy_without_blas_threads():
    env = {k: v for k, v in os.environ.items() if k not in CHOSEN_VARS}
    out = subprocess.run(
        [sys.executable, "-c", _THREADS],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout.split()
    assert out[-2:] == ["1", "1"], out


def test_the_zenoh_flags_are_where_the_readme_says() -> None:
    """README, "What is here": the node programs take zenoh-python's examples'
    flags; the launchers those that are theirs to choose."""
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert "The node programs (`agent`, `worldsim`, `leader`) take the Zenoh flags" in readme
    node = {"-m", "--mode", "-e", "--connect", "-l", "--listen", "-c", "--config", "--cfg"}
    node |= {"--multicast-scouting", "--no-multicast-scouting"}
    want = {
        **dict.fromkeys(("agent", "worldsim", "leader"), node),
        "run": {"-l", "--listen", "-c", "--config", "--cfg"},
        "router": {"-l", "--listen", "-c", "--config", "--cfg"},
        "agents": {"-e", "--connect", "-c", "--config", "--cfg"},
    }
    zenoh_flags = node
    for command, flags in want.items():
        sub = build_parser(command)._subparsers._group_actions[0].choices[command]
        has = {o for a in sub._actions for o in a.option_strings} & zenoh_flags
        assert has == flags, (command, sorted(has ^ flags))


@pytest.mark.parametrize(
    "flags",
    [
        ["--viewer"],
        ["--robots", "0"],
        ["--listen", "tcp/127.0.0.1:7447"],
        ["--mcap"],
        ["--allow-open"],
        ["--cfg", "transport/unicast/max_links:2"],
    ],
)
def test_an_in_memory_run_refuses_what_only_processes_over_zenoh_do(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str]
) -> None:
    """They were ignored without a word (`--robots 0` ran every robot)."""
    f = _write(tmp_path, small_raw(n=3, duration=1.0, dt=0.05))
    out = tmp_path / "out"
    assert main(["run", str(f), "--transport", "memory", "--out", str(out), *flags]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"{flags[0]}: only a run of processes over Zenoh has it" in err, err
    assert not out.exists()


def test_an_in_memory_run_says_where_its_results_are(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """As a run of processes does: it said nothing of them (nor of drops)."""
    f = _write(tmp_path, small_raw(n=3, duration=1.0, dt=0.05))
    out = tmp_path / "out"
    args = ["run", str(f), "--transport", "memory", "--no-report", "--out", str(out)]
    assert main(args) == 0
    text = " ".join(capsys.readouterr().err.split())
    assert f"results in {out} (latency.json)" in text, text
    assert "dropped messages" not in text  # a clean run dropped nothing


# The console script's main (sys.argv, argv None) on a refused scenario, then
# what the collector holds frozen when the interpreter begins its exit.
_EXIT = """
import atexit, gc, sys
atexit.register(lambda: print("frozen", gc.get_freeze_count()))
from launch.cli import main
sys.argv = ["zenform", sys.argv[1], "no-such-scenario.toml"]
sys.exit(main())
"""


def test_the_console_script_leaves_an_offline_jobs_objects_to_the_exit(tmp_path):
    """`zenform simulate` freezes the collector before the interpreter exits
    (its last collections walked every object only to free it: launch/cli.py);
    a job with a network (sweep) does not, nor main given a command line, as a
    test or another program calls it."""
    frozen = {}
    for command in ("simulate", "sweep"):
        out = subprocess.run(
            [sys.executable, "-c", _EXIT, command],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 2 and "no-such-scenario.toml" in out.stderr + out.stdout
        frozen[command] = int(out.stdout.split("frozen")[-1])
    assert frozen["simulate"] > 1000 and frozen["sweep"] == 0  # every object the job left
    before = gc.get_freeze_count()
    assert main(["simulate", str(tmp_path / "missing.toml")]) == 2
    assert gc.get_freeze_count() == before
