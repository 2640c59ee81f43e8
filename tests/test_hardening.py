"""Issue 12 ("Hardening"): each test sends exactly the input the issue names.

Every child process is started in its own process group and killed by that
group if it outlives its time; every endpoint is on loopback.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from tests.conftest import ROOT, pid_running, small_raw


def _scenario(tmp_path: Path, n: int = 2, duration: float = 5.0, **extra: object) -> Path:
    raw = small_raw(n=n, duration=duration, dt=0.05)
    raw.update(extra)
    path = tmp_path / "small.toml"
    path.write_text(tomli_w.dumps(raw))
    return path


def _start(args: list[str]) -> subprocess.Popen[str]:
    env = dict(os.environ, COLUMNS="80")  # rich's narrowest usual width: lines must not wrap
    return subprocess.Popen(
        [sys.executable, "-m", "launch.cli", *args],
        cwd=ROOT,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def _finish(p: subprocess.Popen[str], timeout: float) -> tuple[int, str, str]:
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate(timeout=10)
        pytest.fail(f"zenform did not finish in {timeout} s:\n{err[-3000:]}")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)  # stragglers of its group, if any
    return p.returncode, out, err


def zenform(args: list[str], timeout: float = 60.0) -> tuple[int, str, str]:
    return _finish(_start(args), timeout)


def _one_error_line(err: str, *needles: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    for n in needles:
        assert n in lines[0], (n, err)


# --- item 9: ordinary mistakes are one error line naming flag and value, exit 2 ---


@pytest.mark.parametrize(
    ("flag", "value", "expected"),
    [
        ("--robots", "20-30", "expected ids in 0..14"),
        ("--robots", "x", "expected ids like 0-7,9"),
        ("--robots", "5-3", "5-3 is empty; expected low-high, low <= high"),
        ("--namespace", "zenform/*/run", "no wildcards"),
        ("--namespace", "zenform//run", "non-empty chunks"),
    ],
)
def test_bad_run_flag_is_one_error_line(
    tmp_path: Path, flag: str, value: str, expected: str
) -> None:
    sc = _scenario(tmp_path, n=15)
    rc, _, err = zenform(["run", str(sc), "--out", str(tmp_path / "out"), flag, value])
    assert rc == 2
    _one_error_line(err, flag, f'"{value}"', expected)


def test_out_that_is_a_file_is_one_error_line(tmp_path: Path) -> None:
    sc = _scenario(tmp_path)
    afile = tmp_path / "afile"
    afile.write_text("x")
    for cmd in ("run", "simulate"):
        rc, _, err = zenform([cmd, str(sc), "--out", str(afile)])
        assert rc == 2
        _one_error_line(err, "--out", f'"{afile}"', "is a file")


def test_unwritable_out_is_one_error_line(tmp_path: Path) -> None:
    sc = _scenario(tmp_path)
    (tmp_path / "afile").write_text("x")
    bad = tmp_path / "afile" / "out"  # under a file: no user (root included) can write it
    rc, _, err = zenform(["run", str(sc), "--out", str(bad)])
    assert rc == 2
    _one_error_line(err, "--out", f'"{bad}"', "cannot write there")


def test_listen_port_in_use_is_one_error_line(tmp_path: Path) -> None:
    sc = _scenario(tmp_path)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        out = tmp_path / "out"
        rc, _, err = zenform(["run", str(sc), "--out", str(out), "--listen", endpoint])
    assert rc == 2
    _one_error_line(err, "--listen", f'"{endpoint}"', "Address already in use")
    assert not any(out.iterdir())  # nothing left that would block a retry


def test_error_keeps_square_brackets(capsys: pytest.CaptureFixture[str]) -> None:
    from zenform.console import error

    error("robots.poses = [foo]: expected a list of 2 [x, y, theta]")
    err = capsys.readouterr().err
    assert err == "error: robots.poses = [foo]: expected a list of 2 [x, y, theta]\n"


# --- items 5 and 6: no stale results; a dead child is named, with its log ---


def _wait_for_pids(out: Path, timeout: float = 30.0) -> dict[str, int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError, ValueError):
            return dict(json.loads((out / "pids.json").read_text()))
        time.sleep(0.1)
    pytest.fail(f"no {out / 'pids.json'} after {timeout} s")


def _kill_pids(pids: dict[str, int]) -> None:
    for pid in pids.values():
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, signal.SIGKILL)  # each child leads its own group


def _long_run(sc: Path, out: Path, *extra: str) -> list[str]:
    return [
        "run",
        str(sc),
        "--out",
        str(out),
        "--run-mode",
        "realtime",
        "--no-rerun",
        "--no-report",
        "--quiet",
        *extra,
    ]


def test_run_into_an_earlier_runs_folder_is_refused(tmp_path: Path) -> None:
    sc = _scenario(tmp_path)
    out = tmp_path / "out"
    assert zenform(["simulate", str(sc), "--out", str(out), "--no-report"])[0] == 0
    before = sorted(p.name for p in out.iterdir())
    for cmd in ("run", "simulate"):
        rc, _, err = zenform([cmd, str(sc), "--out", str(out)])
        assert rc == 2
        _one_error_line(err, "--out", f'"{out}"', "not empty", "--force")
    assert sorted(p.name for p in out.iterdir()) == before


def test_force_clears_an_earlier_runs_results_and_nothing_else(tmp_path: Path) -> None:
    """A slip of --out (the scenarios' folder, a thesis's) with --force must not
    delete what no run wrote there: it is refused, naming the first such file."""
    sc = _scenario(tmp_path)
    out = tmp_path / "out"
    assert zenform(["simulate", str(sc), "--out", str(out), "--no-report"])[0] == 0
    (out / "thesis.tex").write_text("two years of work\n")
    (out / "sub").mkdir()
    (out / "sub" / "data.csv").write_text("1,2\n")
    before = sorted(p.name for p in out.iterdir())
    rc, _, err = zenform(["simulate", str(sc), "--out", str(out), "--force", "--no-report"])
    assert rc == 2
    _one_error_line(err, "--out", f'"{out}"', '"sub" and 1 more', "no zenform run writes")
    assert sorted(p.name for p in out.iterdir()) == before
    assert (out / "thesis.tex").read_text() == "two years of work\n"
    # with only a run's results (and a killed writer's temporary file) it clears them
    for name in ("thesis.tex", "sub/data.csv", "sub"):
        p = out / name
        p.rmdir() if p.is_dir() else p.unlink()
    (out / ".report.png.tmp").write_bytes(b"half")
    assert zenform(["simulate", str(sc), "--out", str(out), "--force", "--no-report"])[0] == 0
    assert not (out / ".report.png.tmp").exists()
    # inside a folder a run writes, only what it writes there
    (out / "record").mkdir()
    (out / "record" / "chunk-000000.npz").write_bytes(b"")
    (out / "record" / "notes.txt").write_text("mine\n")
    rc, _, err = zenform(["simulate", str(sc), "--out", str(out), "--force", "--no-report"])
    assert rc == 2 and (out / "record" / "notes.txt").exists()
    _one_error_line(err, '"record/notes.txt", which no zenform run writes')
    # the scenario being run, kept in its own results folder: never cleared
    (out / "record" / "notes.txt").unlink()
    mine = out / "scenario.toml"
    mine.write_text(sc.read_text() + "# my notes\n")
    rc, _, err = zenform(["simulate", str(mine), "--out", str(out), "--force", "--no-report"])
    assert rc == 2 and mine.read_text().endswith("# my notes\n")
    _one_error_line(err, "holds the scenario being run")


def test_failed_run_with_force_shows_no_stale_results_and_names_the_dead_child(
    tmp_path: Path,
) -> None:
    sc = _scenario(tmp_path, duration=600.0)
    out = tmp_path / "out"
    assert zenform(["simulate", str(sc), "--out", str(out), "--no-report"])[0] == 0
    assert (out / "metrics.json").exists()
    p = _start(_long_run(sc, out, "--force"))
    pids: dict[str, int] = {}
    try:
        pids = _wait_for_pids(out)
        time.sleep(2.0)  # worldsim running, its log begun
        os.kill(pids["worldsim"], signal.SIGKILL)  # the child dies: exactly the input
        rc, stdout, err = _finish(p, timeout=60)
    finally:
        _kill_pids(pids)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    assert rc != 0
    assert "Traceback" not in err
    assert f"worldsim (pid {pids['worldsim']}) died: killed by SIGKILL; results are missing" in err
    assert f"lines of {out / 'logs' / 'worldsim.log'}" in err
    assert "results are missing: no metrics.json" in err
    assert "settle_time_s" not in stdout + err  # the earlier run's metrics are not shown
    assert not (out / "metrics.json").exists()
    assert not (out / "trajectory.npz").exists()  # `zenform report` cannot rebuild the old run


# --- item 7: killing the launcher kills its children ---


def _what_they_do(alive: dict[str, int], out: Path) -> str:
    """For a failure message: each live child's state, kernel wait and threads'
    waits (/proc), the end of its log, and a py-spy stack where py-spy is installed."""
    lines = []
    for name, pid in alive.items():
        proc = Path(f"/proc/{pid}")
        with contextlib.suppress(OSError):
            state = (proc / "stat").read_text().rsplit(")", 1)[1].split()[0]
            waits = sorted({(t / "wchan").read_text() for t in (proc / "task").iterdir()})
            lines.append(f"{name} (pid {pid}): state {state}, thread waits {waits}")
        log = out / "logs" / f"{name}.log"
        if log.exists():
            lines.append(f"  log: {log.read_text()[-600:]!r}")
        spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
        if Path(spy).exists():
            dump = subprocess.run(
                [spy, "dump", "--pid", str(pid)], capture_output=True, text=True, timeout=20
            )
            lines.append(dump.stdout[-3000:])
    return "\n".join(lines)


def test_sigkill_of_the_launcher_leaves_no_child_running(tmp_path: Path) -> None:
    sc = _scenario(tmp_path, duration=3600.0)
    out = tmp_path / "out"
    p = _start(_long_run(sc, out))
    pids: dict[str, int] = {}
    try:
        pids = _wait_for_pids(out)
        assert set(pids) == {"worldsim", "leader", "agent-0", "agent-1"}
        time.sleep(2.0)  # the run under way
        assert all(pid_running(pid) for pid in pids.values())
        os.kill(p.pid, signal.SIGKILL)  # the launcher only: no chance to stop its children
        p.communicate(timeout=10)
        # the parent-death SIGTERM starts each child's orderly wind-down: worldsim
        # may take its stop grace (20 s, zenform.nodes.runloop.serve) to write results
        deadline = time.monotonic() + 40.0
        while any(pid_running(pid) for pid in pids.values()) and time.monotonic() < deadline:
            time.sleep(0.1)
        alive = {name: pid for name, pid in pids.items() if pid_running(pid)}
        assert not alive, f"children outlived their launcher by 40 s: {_what_they_do(alive, out)}"
    finally:
        _kill_pids(pids)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)


# --- item 12: no unauthenticated router beyond loopback unless asked for ---


def test_router_listens_on_loopback_by_default() -> None:
    from launch.cli import build_parser
    from launch.main import ROUTER_LISTEN, is_loopback

    ns = build_parser().parse_args(["router"])
    assert ns.listen == [] and not ns.allow_open
    assert ROUTER_LISTEN == "tcp/127.0.0.1:7447"
    local = ["tcp/127.0.0.1:7447", "tls/127.0.0.2:1", "tcp/[::1]:7447", "tcp/localhost:1"]
    assert all(is_loopback(e) for e in [*local, "unixsock-stream//tmp/z.sock"])
    exposed = ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/192.168.1.10:7447", "tcp/host-a:7447"]
    assert not any(is_loopback(e) for e in exposed)


@pytest.mark.parametrize("cmd", ["router", "run"])
def test_open_listen_without_secure_or_allow_open_is_refused(tmp_path: Path, cmd: str) -> None:
    endpoint = "tcp/0.0.0.0:7447"  # refused before anything binds it
    args = ["router"] if cmd == "router" else ["run", str(_scenario(tmp_path))]
    args += ["--out", str(tmp_path / "out")] if cmd == "run" else []
    rc, _, err = zenform([*args, "--listen", endpoint], timeout=30)
    assert rc == 2
    _one_error_line(err, "--listen", f'"{endpoint}"', "--secure", "--allow-open")


def test_allow_open_warns(capsys: pytest.CaptureFixture[str]) -> None:
    from launch.main import check_listen

    check_listen(["tcp/0.0.0.0:7447"], None, allow_open=True)  # checks, binds nothing
    err = capsys.readouterr().err
    assert err.startswith('warning: --listen "tcp/0.0.0.0:7447": listening beyond this host')
    check_listen(["tcp/0.0.0.0:7447"], Path("secure"), allow_open=False)  # --secure: no warning
    check_listen(["tcp/127.0.0.1:7447"], None, allow_open=False)
    assert capsys.readouterr().err == ""


# --- item 8: limits named with key and value ---


def _raises(raw: dict[str, object], *needles: str) -> None:
    from zenform.config.errors import ScenarioError
    from zenform.config.scenario import parse_scenario

    with pytest.raises(ScenarioError) as exc:
        parse_scenario(raw)
    for n in needles:
        assert n in str(exc.value), (n, str(exc.value))


def test_scenario_limits_name_key_and_value() -> None:
    from zenform.config.scenario import MAX_OBSTACLES
    from zenform.transport import wire

    assert MAX_OBSTACLES == wire.MAX_OBSTACLES == 1024
    _raises(small_raw(n=1001), "robots.ring.count = 1001", "at most 1000 robots")
    raw = small_raw(n=2)
    raw["robots"] = {"displacements": [[float(i), 0.0] for i in range(1001)], "poses": []}
    _raises(raw, 'robots.displacements = "<1001 entries>"', "at most 1000 robots")
    obstacles = [[float(i), 50.0] for i in range(1025)]
    _raises(small_raw(n=2, obstacles=obstacles), '"<1025 entries>"', "at most 1024 obstacles")
    _raises(small_raw(n=2, duration=1e6, dt=0.01), "scenario.dt = 0.01", "at most 1e+07 steps")
    for v, expected in ((101.0, "|v| <= 100 m/s"), (float("inf"), "a finite number")):
        raw = small_raw(n=2)
        raw["leader"]["segments"] = [{"duration": 1.0, "v": v, "w": 0.0}]  # type: ignore[index]
        _raises(raw, f"leader.segments[0].v = {v!r}", expected)
    raw = small_raw(n=2)
    raw["leader"]["segments"] = [{"duration": 1.0, "v": 0.2, "w": float("nan")}]  # type: ignore[index]
    _raises(raw, "leader.segments[0].w = nan", "a finite number")
    from zenform.config.scenario import parse_scenario

    raw = small_raw(n=1000)  # the limits themselves are accepted
    del raw["robots"]["random_poses"]  # type: ignore[attr-defined]
    raw["robots"]["poses"] = [[2.0 * i, -50.0, 0.0] for i in range(1000)]  # type: ignore[index]
    assert parse_scenario(raw).n_robots == 1000
    assert parse_scenario(small_raw(n=2, duration=1e5, dt=0.01)).n_steps == 10**7


def test_run_refuses_more_agent_processes_than_the_cap(tmp_path: Path) -> None:
    raw = small_raw(n=201)
    raw["robots"]["random_poses"] = {  # type: ignore[index]
        "x": [-200.0, 200.0],
        "y": [-200.0, 200.0],
        "min_spacing": 1.5,
    }
    sc = tmp_path / "many.toml"
    sc.write_text(tomli_w.dumps(raw))
    rc, _, err = zenform(["run", str(sc), "--out", str(tmp_path / "out")])
    assert rc == 2
    _one_error_line(err, '--robots "all": 201 agent processes', "at most 200")
    rc, _, err = zenform(["run", str(sc), "--out", str(tmp_path / "out"), "--robots", "0-200"])
    assert rc == 2
    _one_error_line(err, '--robots "0-200": 201 agent processes')


def test_nan_or_inf_poses_are_never_settled() -> None:
    import numpy as np

    from zenform.config.scenario import parse_scenario
    from zenform.law.simulate import Trajectory
    from zenform.outputs.metrics import compute_metrics

    sc = parse_scenario(small_raw(n=2))
    k = 10
    t = np.arange(k) * sc.dt
    leader = np.zeros((k, 3))
    leader[:, 0] = t * 0.2
    pose = np.zeros((k, 2, 3))
    pose[..., :2] = leader[:, None, :2] + sc.displacements[None]  # exactly on the formation
    zeros = np.zeros((k, 2))

    def metrics(p: np.ndarray) -> dict[str, object]:
        tr = Trajectory(t, p, p.copy(), zeros, zeros, zeros.astype(bool), leader)
        return compute_metrics(tr, sc)

    ok = metrics(pose)
    assert ok["settled"] is True and ok["diverged"] is False
    for bad in (float("nan"), float("inf")):
        p = pose.copy()
        p[5:, 1, 0] = bad
        m = metrics(p)
        assert m["settled"] is False and m["diverged"] is True, m
        assert m["diverged_time_s"] == pytest.approx(t[5])


# --- item 10: an obstacle on a start pose is warned about on load ---


def _on_obstacle() -> dict[str, object]:
    raw = small_raw(n=2, duration=1.0, obstacles=[[0.4, 0.0], [20.0, 20.0]])
    del raw["robots"]["random_poses"]  # type: ignore[attr-defined]
    raw["robots"]["poses"] = [[-6.0, 0.0, 0.0], [0.0, 0.0, 0.0]]  # type: ignore[index]
    return raw  # robot 1 is 0.4 m from obstacle 0: closer than 0.3 + 0.3 m


def test_obstacle_on_a_start_pose_is_a_warning() -> None:
    from zenform.config.scenario import parse_scenario

    sc = parse_scenario(_on_obstacle())
    assert len(sc.warnings) == 1
    w = sc.warnings[0]
    assert w.startswith("robots.poses[1] = [0.0, 0.0, 0.0] is 0.4 m from obstacles[0]"), w
    # a body contact, not a collision (metrics.json counts collisions at l < r = 0.3 m)
    assert "0.6 m: their bodies overlap at t = 0 (a body contact)" in w
    assert parse_scenario(small_raw(n=2)).warnings == ()


def test_robots_on_each_other_at_the_start_are_a_warning() -> None:
    """Two robots on one pose collided at t = 0 (collisions 1, commands at the
    bases' bound) with no word of warning; one on an obstacle was warned of."""
    from zenform.config.scenario import parse_scenario

    raw = small_raw(n=3, duration=1.0)
    del raw["robots"]["random_poses"]  # type: ignore[attr-defined]
    raw["robots"]["poses"] = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.65, 0.0, 0.0]]  # type: ignore[index]
    w = parse_scenario(raw).warnings
    assert len(w) == 2, w  # 0-1 (0.1 m) and 1-2 (0.55 m); 0-2 are 0.65 m apart
    assert w[0].startswith("robots.poses[0] = [0.0, 0.0, 0.0] and robots.poses[1] = [0.1, 0.0")
    assert "0.1 m apart" in w[0] and "a collision too" in w[0]
    assert "0.55 m apart" in w[1] and "collision" not in w[1]


def test_simulate_prints_the_obstacle_warning(tmp_path: Path) -> None:
    sc = tmp_path / "on.toml"
    sc.write_text(tomli_w.dumps(_on_obstacle()))
    rc, _, err = zenform(["simulate", str(sc), "--out", str(tmp_path / "out"), "--no-report"])
    assert rc == 0
    lines = [ln for ln in err.splitlines() if ln.startswith("warning:")]
    assert len(lines) == 1 and "robots.poses[1]" in lines[0] and "obstacles[0]" in lines[0]


# --- a router that is not there, a broken Zenoh config: one line, never a traceback ---


def _no_router() -> str:
    with socket.socket() as s:  # a port nothing listens on (bound, released)
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def test_an_agent_whose_router_is_not_there_says_so_in_one_line(tmp_path: Path) -> None:
    sc, where = _scenario(tmp_path), _no_router()
    args = ["agent", str(sc), "--robot", "1", "-m", "client", "-e", where, "--ready-timeout", "2"]
    rc, _, err = zenform(args)
    assert rc == 2
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("zenoh: ")]
    assert len(lines) == 1, err
    assert lines[0].startswith("zenform: error: could not open a Zenoh session to " + where), err
    assert "Unable to connect" in lines[0] and "zenform router" in lines[0], err


def test_agents_whose_router_is_not_there_fail_and_say_why(tmp_path: Path) -> None:
    """`zenform agents` used to wait out its agents and exit 0 with nothing said
    (their errors went to no log without --log-dir)."""
    sc, where = _scenario(tmp_path), _no_router()
    args = ["agents", str(sc), "--robots", "0-1", "-e", where, "--namespace", "zenform/gone"]
    rc, out, err = zenform([*args, "--ready-timeout", "2"])
    assert rc == 1, out + err
    assert "Traceback" not in err, err
    assert err.count("could not open a Zenoh session to " + where) == 2, err
    for i in (0, 1):
        assert f"agent-{i}: exit code 2:" in err, err


@pytest.mark.parametrize("content", [None, "{mode: "])
def test_a_zenoh_config_that_cannot_be_read_is_one_error_line(
    tmp_path: Path, content: str | None
) -> None:
    sc, cfg = _scenario(tmp_path), tmp_path / "zenoh.json5"
    if content is not None:
        cfg.write_text(content)
    rc, _, err = zenform(["run", str(sc), "--out", str(tmp_path / "out"), "-c", str(cfg)])
    assert rc == 2
    _one_error_line(err, "--config", f'"{cfg}"', "expected a Zenoh JSON5 config file")


def test_a_listen_endpoint_that_is_no_endpoint_is_named_as_such(tmp_path: Path) -> None:
    sc = _scenario(tmp_path)
    for extra in ([], ["--allow-open"]):
        args = ["run", str(sc), "--out", str(tmp_path / "o"), "--listen", "garbage", *extra]
        rc, _, err = zenform(args)
        assert rc == 2
        _one_error_line(err, '--listen "garbage"', "expected a Zenoh endpoint")


def test_report_of_a_folder_that_is_not_there_says_so(tmp_path: Path) -> None:
    gone = tmp_path / "gone"
    rc, _, err = zenform(["report", str(gone)])
    assert rc == 2
    _one_error_line(err, f'run_dir "{gone}": no such folder')


def test_report_of_a_folder_without_samples_or_with_a_damaged_npz_says_so(tmp_path: Path) -> None:
    """Both were tracebacks (FileNotFoundError from record/, or numpy's)."""
    sc, out = _scenario(tmp_path), tmp_path / "out"
    assert zenform(["simulate", str(sc), "--out", str(out), "--no-report"])[0] == 0
    npz = out / "trajectory.npz"
    npz.write_bytes(npz.read_bytes()[:100])  # cut short
    rc, _, err = zenform(["report", str(out)])
    assert rc == 2
    _one_error_line(err, f'"{npz}": unreadable', "expected the arrays zenform writes")
    npz.unlink()  # and no record/ to rebuild from (a simulate folder has none)
    rc, _, err = zenform(["report", str(out)])
    assert rc == 2
    _one_error_line(err, "no trajectory.npz and no readable chunk in record/")


def test_report_of_garbled_files_is_an_error_line_or_a_rebuild_never_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Bytes overwritten at random in trajectory.npz, and in record/'s chunks (a
    disk's damage, a copy cut short): numpy's and zipfile's readers then raise
    zlib.error and NotImplementedError as well as the usual few."""
    from launch.cli import main

    sc, out = _scenario(tmp_path, duration=1.0), tmp_path / "run"
    argv = ["run", str(sc), "--out", str(out), "--transport", "memory", "--quiet"]
    assert main([*argv, "--no-rerun", "--no-report"]) == 0
    npz, chunks = out / "trajectory.npz", sorted((out / "record").glob("chunk-*.npz"))
    good = {f: f.read_bytes() for f in (npz, *chunks)}
    rng = np.random.default_rng(2019)
    for trial in range(40):
        for f, data in good.items():
            f.write_bytes(data)
        target = npz if trial % 2 else chunks[0]
        data = bytearray(good[target])
        for at in rng.integers(0, len(data), size=int(rng.integers(1, 8))):
            data[int(at)] = int(rng.integers(0, 256))
        target.write_bytes(bytes(data))
        if target is not npz:
            npz.unlink()  # a killed run's folder: rebuilt from record/
        rc = main(["report", str(out), "--no-report"])
        err = capsys.readouterr().err
        assert rc in (0, 2), (trial, err)
        assert "Traceback" not in err, (trial, err)
        if rc == 2:
            assert err.count("error:") == 1, (trial, err)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_in_memory_run_stopped_midway_writes_its_results(tmp_path: Path, sig: int) -> None:
    """As a run of processes does: Ctrl-C, or a sweep's timeout (SIGTERM), ends
    the run, and its folder holds what it ran (it held only the record)."""
    sc = _scenario(tmp_path, duration=600.0)
    out = tmp_path / "out"
    p = _start(["run", str(sc), "--out", str(out), "--transport", "memory", "--no-report"])
    try:
        deadline = time.monotonic() + 60
        while not list((out / "record").glob("chunk-*.npz")):  # it is running
            assert time.monotonic() < deadline and p.poll() is None, "the run did not start"
            time.sleep(0.1)
        p.send_signal(sig)
        rc, out_text, err = _finish(p, timeout=60)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    assert rc == 130, out_text + err
    assert "Traceback" not in err
    assert "interrupted: the results are those of the run so far" in out_text + err
    metrics = json.loads((out / "metrics.json").read_text())
    assert 0 < metrics["samples"] < 600 / 0.05
    assert (out / "trajectory.npz").is_file()
    kinds = [json.loads(ln)["kind"] for ln in (out / "events.jsonl").read_text().splitlines()]
    assert "run_interrupted" in kinds
