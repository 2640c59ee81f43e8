"""zenform sweep: --vary parsing, the run grid, results.csv and resume, summary, figure,
and real sweeps of the central simulator in child processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tomli_w

from launch.sweep import EXIT_SOME_FAILED, build_parser
from launch.sweep import main as sweep_main
from tests.conftest import ROOT, small_raw
from zenform.config.scenario import apply_overrides
from zenform.experiments import sweep as sw
from zenform.law.simulate import unmodelled_key

# --- parse_vary -------------------------------------------------------------------


def test_parse_vary_reads_toml_scalars():
    key, vals = sw.parse_vary("network.delay=0,0.05,0.1")
    assert key == "network.delay" and vals == [0, 0.05, 0.1]
    assert type(vals[0]) is int and type(vals[1]) is float
    assert sw.parse_vary("runtime.mode=lockstep, realtime") == (
        "runtime.mode",
        ["lockstep", "realtime"],
    )
    assert sw.parse_vary('a.b="x,y",true,1e-3') == ("a.b", ["x,y", True, 0.001])
    assert sw.parse_vary("control.v_max=inf")[1] == [float("inf")]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("network.delay", '--vary "network.delay": expected KEY=V1,V2,...'),
        ("c2=0.3,0.5", '--vary "c2=0.3,0.5": expected a dotted KEY like control.c2'),
        ("control.c2=", "expected at least one value"),
        ("control.c2=0.3,,0.5", "empty value"),
        ("control.c2=0.3,0.o5", "'0.o5' is not a value; expected numbers"),
        ("control.c2=[1,2]", "'[1' is not a value"),
        ("control.c2=0.3,0.3", "0.3 appears twice; expected distinct values"),
        ("scenario.seed=1,2", "the seeds are set by --seeds"),
    ],
)
def test_parse_vary_errors_quote_the_text_and_say_what_was_expected(text, expected):
    with pytest.raises(sw.SweepError) as exc:
        sw.parse_vary(text)
    assert f'--vary "{text}"' in str(exc.value) and expected in str(exc.value)


# --- expand -----------------------------------------------------------------------


def test_expand_is_the_product_times_seeds():
    varies = [sw.parse_vary("network.delay=0,0.05,0.1"), sw.parse_vary("control.c2=0.3,0.5")]
    specs = sw.expand(varies, seeds=5, base_seed=10)
    assert len(specs) == 3 * 2 * 5
    assert len({s.run_id for s in specs}) == len(specs)
    assert [s.seed for s in specs[:5]] == [10, 11, 12, 13, 14]
    combos = {s.params for s in specs}
    assert len(combos) == 6 and (("network.delay", 0.05), ("control.c2", 0.5)) in combos
    # stable: the same sweep gives the same ids, in the same order
    assert [s.run_id for s in sw.expand(varies, 5, 10)] == [s.run_id for s in specs]


def test_run_id_and_overrides():
    spec = sw.RunSpec(params=(("network.delay", 0.05),), seed=3)
    assert spec.run_id == "network.delay=0.05__seed=3"
    assert spec.overrides() == ["network.delay=0.05", "scenario.seed=3"]
    # the overrides give back the exact values
    raw = apply_overrides({}, spec.overrides())
    assert raw == {"network": {"delay": 0.05}, "scenario": {"seed": 3}}
    # strings and odd characters: folder-safe, with a hash so ids stay distinct
    a = sw.RunSpec(params=(("runtime.name", "a b/c"),), seed=0)
    b = sw.RunSpec(params=(("runtime.name", "a_b_c"),), seed=0)
    assert "/" not in a.run_id and " " not in a.run_id and a.run_id != b.run_id
    assert a.run_id == sw.RunSpec(params=(("runtime.name", "a b/c"),), seed=0).run_id
    assert apply_overrides({}, a.overrides())["runtime"]["name"] == "a b/c"
    assert sw.expand([], seeds=2, base_seed=0)[1].run_id == "seed=1"


def test_expand_rejects_bad_grids():
    with pytest.raises(sw.SweepError, match="given twice"):
        sw.expand([("control.c2", [0.3]), ("control.c2", [0.5])], 1, 0)
    with pytest.raises(sw.SweepError, match="--seeds 0"):
        sw.expand([("control.c2", [0.3])], 0, 0)


# --- rows, results.csv, resume ----------------------------------------------------


def _fake_run(out: Path, spec: sw.RunSpec, **metrics) -> Path:
    d = out / sw.RUNS / spec.run_id
    d.mkdir(parents=True, exist_ok=True)
    m = {"collisions": 0, "min_robot_distance": 1.5, "settle_time_s": 9.0, **metrics}
    (d / "metrics.json").write_text(json.dumps(m))
    return d


def test_row_from_run_reads_metrics_and_latency(tmp_path):
    spec = sw.RunSpec(params=(("network.delay", 0.1),), seed=2)
    d = _fake_run(tmp_path, spec, min_obstacle_distance=None, rms_error_after_settle=0.02)
    agents = {
        str(i): {"pose_age_ms": {"p50": p50, "p99": p99, "max": 200.0}}
        for i, (p50, p99) in enumerate([(1.0, 5.0), (3.0, 7.0), (10.0, 100.0)])
    }
    (d / "latency.json").write_text(json.dumps({"agents": agents, "sense_act_ms": {"p99": 4.5}}))
    row = sw.row_from_run(spec, d, wall_s=1.23456)
    assert row["status"] == "ok" and row["error"] == ""
    assert row["network.delay"] == 0.1 and row["seed"] == 2 and row["run_id"] == spec.run_id
    assert row["collisions"] == 0 and row["min_obstacle_distance"] is None
    assert row["pose_age_p50_ms"] == 3.0 and row["pose_age_p99_ms"] == 7.0
    assert row["sense_act_p99_ms"] == 4.5 and row["wall_s"] == 1.235
    assert set(row) == set(sw.columns([("network.delay", [0.1])]))
    # a simulate folder: no latency figures
    d2 = _fake_run(tmp_path, sw.RunSpec(params=(("network.delay", 0),), seed=2))
    assert sw.row_from_run(spec, d2)["pose_age_p99_ms"] is None
    # no metrics.json: a failed row saying so; the runner's reason wins
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = sw.row_from_run(spec, empty)
    assert bad["status"] == "failed" and "no metrics.json" in bad["error"]
    assert sw.row_from_run(spec, d, error="timeout")["status"] == "failed"


def test_csv_round_trip_and_torn_rows(tmp_path):
    varies = [("control.c2", [0.3]), ("runtime.mode", ["realtime"])]
    cols = sw.columns(varies)
    spec = sw.expand(varies, 1, 4)[0]
    row = sw.row_from_run(spec, _fake_run(tmp_path, spec, freeze_share=0.25), wall_s=2.0)
    path = tmp_path / sw.RESULTS
    sw.append_row(path, row, cols)
    back = sw.read_rows(path)
    assert back == [row]
    # a string value is written as it was given, and still read back exactly
    assert ",realtime," in path.read_text() and '"realtime"' not in path.read_text()
    assert "| realtime |" in sw.summarise(back, varies)
    for v in ("none", "true", "a b", "1", 0.05, True):
        assert sw.parse_toml_scalar(sw.value_text(v)) == v
    with open(path, "a") as f:
        f.write("control.c2=0.5__seed=4,0.5,4,o")  # a crash mid-row
    sw.append_row(path, {**row, "status": "failed", "error": 'boom, "quoted"\nsecond'}, cols)
    back = sw.read_rows(path)
    assert [r["status"] for r in back] == ["ok", "failed"]
    assert back[1]["error"] == 'boom, "quoted" second'
    with pytest.raises(sw.SweepError, match="expected the same --vary keys"):
        sw.check_header(path, sw.columns([("control.c1", [0.1])]))
    sw.check_header(path, cols)  # same keys: fine


def test_pending_skips_only_ok_rows_with_complete_folders(tmp_path):
    varies = [("control.c2", [0.3, 0.4, 0.5, 0.6, 0.7])]
    cols = sw.columns(varies)
    done, no_folder, failed, never, retried_ok = sw.expand(varies, 1, 0)
    path = tmp_path / sw.RESULTS
    for spec, error in [(done, ""), (no_folder, ""), (failed, "exit code 1")]:
        d = _fake_run(tmp_path, spec)
        sw.append_row(path, sw.row_from_run(spec, d, error=error), cols)
    # a run that failed once and then passed: its latest row counts
    d = _fake_run(tmp_path, retried_ok)
    sw.append_row(path, sw.row_from_run(retried_ok, d, error="timeout"), cols)
    sw.append_row(path, sw.row_from_run(retried_ok, d), cols)
    (tmp_path / sw.RUNS / no_folder.run_id / "metrics.json").unlink()
    todo = sw.pending([done, no_folder, failed, never, retried_ok], tmp_path)
    assert todo == [no_folder, failed, never]
    # a folder whose run ended before its first step is not complete
    (tmp_path / sw.RUNS / done.run_id / "metrics.json").write_text('{"error": "ended"}')
    assert done in sw.pending([done], tmp_path)
    # compaction keeps the latest row per run
    sw.compact(path)
    rows = sw.read_rows(path)
    assert [r["run_id"] for r in rows] == [s.run_id for s in (done, no_folder, failed, retried_ok)]
    assert rows[-1]["status"] == "ok"


# --- summary and figure -----------------------------------------------------------


def _row(c2, seed, status="ok", **m):
    base = dict.fromkeys(sw.METRICS)
    base.update({"collisions": 0, "settle_time_s": 10.0, "min_robot_distance": 1.0})
    base.update(m)
    spec = sw.RunSpec(params=(("control.c2", c2),), seed=seed)
    error = "" if status == "ok" else "exit code 2: error: boom | pipe"
    ids = {"run_id": spec.run_id, "control.c2": c2, "seed": seed}
    return {**ids, **base, "status": status, "error": error}


def test_summarise_medians_sums_and_counts():
    varies = [("control.c2", [0.3, 0.5])]
    rows = [
        _row(0.3, 0, rms_error_after_settle=1.0, collisions=1, settle_time_s=20.0),
        _row(0.3, 1, rms_error_after_settle=2.0, collisions=0, settle_time_s=30.0),
        _row(0.3, 2, rms_error_after_settle=9.0, collisions=2, settle_time_s=10.0),
        _row(0.5, 0, rms_error_after_settle=4.0),
        _row(0.5, 1, rms_error_after_settle=6.0),
        _row(0.5, 2, status="failed", rms_error_after_settle=None, collisions=None),
    ]
    md = sw.summarise(rows, varies)
    assert "6 runs: 5 ok, 1 failed." in md
    # overview: c2, ok, failed, collisions summed, median min dist, settle, rms
    assert "| 0.3 | 3 | 0 | 3 | 1 | 20 | 2 |" in md
    assert "| 0.5 | 2 | 1 | 0 | 1 | 10 | 5 |" in md
    sec_a = md.split("## control.c2 = 0.3")[1].split("## ")[0]
    assert "runs: 3 ok, 0 failed (seeds 0, 1, 2); collisions: 3 in total" in sec_a
    assert "| rms_error_after_settle | 2 | 1 | 9 | 1.5–5.5 | 3 |" in sec_a
    assert "| settle_time_s | 20 | 10 | 30 |" in sec_a
    assert "pose_age_p99_ms" not in sec_a  # no data: no row
    sec_b = md.split("## control.c2 = 0.5")[1].split("## ")[0]
    assert "| rms_error_after_settle | 5 | 4 | 6 |" in sec_b and "1 failed" in sec_b
    assert "## Failed runs" in md and "boom \\| pipe" in md


def test_the_overview_says_how_many_runs_did_not_settle():
    """A run that ended before its formation settled has no settle time
    (compute_metrics): the median is of the others, and the cell says so."""
    varies = [("control.c2", [0.3])]
    rows = [
        _row(0.3, 0, settle_time_s=20.0),
        _row(0.3, 1, settle_time_s=None),
        _row(0.3, 2, settle_time_s=30.0),
    ]
    assert "| 0.3 | 3 | 0 | 0 | 1 | 25 (1 not settled) | – |" in sw.summarise(rows, varies)


def test_plot_writes_a_png(tmp_path):
    varies = [("control.c2", [0.3, 0.5]), ("runtime.mode", ["lockstep", "realtime"])]
    rows = []
    for c2 in (0.3, 0.5):
        for mode in ("lockstep", "realtime"):
            for seed in range(3):
                r = _row(c2, seed, rms_error_after_settle=c2 + seed, pose_age_p99_ms=2.0 + seed)
                rows.append({**r, "runtime.mode": mode})
    rows.append({**_row(0.5, 9, status="failed"), "runtime.mode": "lockstep"})
    path = tmp_path / "sweep.png"
    sw.plot(rows, varies, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # categorical x and no data at all still draw
    sw.plot([], [("runtime.mode", ["a", "b"])], tmp_path / "empty.png")
    assert (tmp_path / "empty.png").stat().st_size > 0


# --- real sweeps of the central simulator ------------------------------------------


def _scenario(tmp_path: Path, name: str = "tiny.toml", duration: float = 2.0) -> Path:
    f = tmp_path / name
    f.write_text(tomli_w.dumps(small_raw(n=2, duration=duration, dt=0.05)))
    return f


def _sweep(*argv: str) -> int:
    return sweep_main(build_parser().parse_args([*argv, "--quiet"]))


def test_sweep_end_to_end_resumes_and_records_failures(tmp_path, capsys):
    f = _scenario(tmp_path)
    out = tmp_path / "sweep"
    args = [str(f), "--vary", "control.c2=0.3,0.6", "--seeds", "2", "--out", str(out)]
    assert _sweep(*args, "--runner", "simulate") == 0
    rows = sw.read_rows(out / sw.RESULTS)
    assert len(rows) == 4 and all(r["status"] == "ok" for r in rows)
    assert sorted((r["control.c2"], r["seed"]) for r in rows) == [
        (0.3, 3),
        (0.3, 4),
        (0.6, 3),
        (0.6, 4),
    ]
    assert all(r["wall_s"] > 0 and r["pose_age_p99_ms"] is None for r in rows)
    assert (out / sw.SUMMARY).read_text().startswith("# Sweep summary")
    assert (out / sw.FIGURE).stat().st_size > 0
    run = out / sw.RUNS / "control.c2=0.6__seed=4"
    assert json.loads((run / "metrics.json").read_text())["collisions"] == 0
    assert "c2 = 0.6" in (run / "scenario.toml").read_text()
    assert not (run / "report.png").exists()  # per-run figures only with --reports

    # the same command again: nothing is run again
    stamps = {p: p.stat().st_mtime_ns for p in (out / sw.RUNS).glob("*/metrics.json")}
    capsys.readouterr()
    assert _sweep(*args) == 0
    assert "4 already done, 0 to run" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert len(sw.read_rows(out / sw.RESULTS)) == 4

    # one bad value: refused before any run, naming it (nothing written)
    bad = tmp_path / "bad"
    rc = _sweep(str(f), "--vary", "scenario.dt=-1,0.05", "--out", str(bad))
    assert rc == 2 and not bad.exists()
    assert "scenario.dt = -1" in " ".join(capsys.readouterr().err.split())
    # one run past its --timeout: a failed row that says so, the sweep carries on (exit 3)
    slow = tmp_path / "slow"
    rc = _sweep(str(f), "--vary", "scenario.duration=1,1e5", "--timeout", "15", "--out", str(slow))
    assert rc == EXIT_SOME_FAILED
    by_d = {r["scenario.duration"]: r for r in sw.read_rows(slow / sw.RESULTS)}
    assert by_d[1]["status"] == "ok" and by_d[1e5]["status"] == "failed"
    assert "timeout: killed after 15 s" in by_d[1e5]["error"]
    assert "## Failed runs" in (slow / sw.SUMMARY).read_text()
    assert "1 run(s) failed" in capsys.readouterr().err


def test_sweep_setup_errors_exit_2(tmp_path, capsys):
    f = _scenario(tmp_path)
    assert _sweep(str(f), "--vary", "control.c2", "--out", str(tmp_path / "a")) == 2
    assert '--vary "control.c2": expected KEY=V1,V2,...' in capsys.readouterr().err
    assert _sweep(str(tmp_path / "nope.toml"), "--out", str(tmp_path / "b")) == 2
    assert _sweep(str(f), "--run-mode", "realtime", "--out", str(tmp_path / "c")) == 2
    assert not (tmp_path / "a").exists()


def test_sweep_timeout_kills_the_run_and_records_it(tmp_path):
    f = _scenario(tmp_path, "long.toml", duration=100000.0)
    out = tmp_path / "t"
    assert _sweep(str(f), "--out", str(out), "--timeout", "1.5") == EXIT_SOME_FAILED
    (row,) = sw.read_rows(out / sw.RESULTS)
    assert row["status"] == "failed" and "timeout: killed after 1.5 s" in row["error"]
    assert 1.5 <= row["wall_s"] < 10


def _ours(marker: str) -> list[int]:
    """pids of live processes whose command line mentions marker."""
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                cmd = (p / "cmdline").read_bytes()
            except OSError:
                continue
            if marker.encode() in cmd and int(p.name) != os.getpid():
                pids.append(int(p.name))
    return pids


@pytest.mark.skipif(not Path("/proc").exists(), reason="needs /proc")
def test_ctrl_c_stops_children_and_exits_130(tmp_path):
    f = _scenario(tmp_path, "long.toml", duration=100000.0)
    out = tmp_path / "interrupted"
    argv = [str(f), "--vary", "control.c2=0.3,0.4,0.5", "--out", str(out), "--jobs", "2"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "launch.sweep", *argv, "--quiet"],
        cwd=ROOT,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 20
        while len(_ours(str(out / sw.RUNS))) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert len(_ours(str(out / sw.RUNS))) == 2  # two runs going
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err.decode()
    assert _ours(str(out / sw.RUNS)) == []  # no child left behind
    assert sw.read_rows(out / sw.RESULTS) == []  # interrupted runs are not failures
    assert len(sw.pending(sw.expand([("control.c2", [0.3, 0.4, 0.5])], 1, 3), out)) == 3


@pytest.mark.parametrize(
    ("flags", "said"),
    [
        (["--vary", "control.cc2=1,2"], "control.cc2: unknown key"),
        (["--vary", "control.c2=1,-2"], "expected a number > 0 (in the runs with control.c2=-2)"),
        (["--set", "control.cc2=1", "--vary", "control.c2=1,2"], "control.cc2: unknown key"),
        (["--vary", "obstacles.5.radius=0.3,0.4"], '--vary "obstacles.5.radius=0.3": obstacles'),
        # what the reference simulator (the default runner) never reads: rows
        # that differ by their seeds alone would say the rate does not matter
        (
            ["--vary", "runtime.control_rate=10,20"],
            "--vary runtime.control_rate: [runtime] is the distributed runtime's",
        ),
        (
            ["--vary", "network.kinds.neighbour_pose.loss=0.1,0.2"],
            "models only neighbour_pose delay of [network]; expected --runner run",
        ),
        (  # the more specific key holds the pose delay whatever network.delay is
            [
                *("--set", "network.kinds.neighbour_pose.delay=0.1"),
                *("--vary", "network.delay=0,0.2", "--vary", "control.c2=0.4,0.5"),
            ],
            "--vary network.delay: no run's neighbour_pose delay changes with it",
        ),
    ],
)
def test_a_bad_key_or_value_is_refused_before_any_run_starts(tmp_path, capsys, flags, said):
    """It used to start every run of the grid, each failing alike, and then lock
    the folder to the bad --set (sweep.json) so that the corrected command was refused."""
    from launch.cli import main

    f = tmp_path / "s.toml"
    f.write_text(tomli_w.dumps(small_raw(n=2, duration=1.0, dt=0.05)))
    out = tmp_path / "sweep"
    assert main(["sweep", str(f), *flags, "--out", str(out), "--quiet"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert said in err, err
    assert not out.exists()  # nothing written: the corrected command runs into it


def test_a_simulate_sweep_says_once_what_its_runs_leave_out(tmp_path, capsys):
    f, out = _scenario(tmp_path, duration=0.5), tmp_path / "sweep"
    args = ["--set", "runtime.control_rate=10", "--vary", "control.c2=0.4,0.5"]
    assert _sweep(str(f), *args, "--out", str(out)) == 0
    said = " ".join(capsys.readouterr().err.split())
    assert said.count("simulate: [runtime] control rates and agents' own clocks") == 1, said
    # what it models may be varied
    assert unmodelled_key("network.kinds.neighbour_pose.delay") is None
    assert unmodelled_key("network.delay") is None and unmodelled_key("agent.predict") is None
    assert unmodelled_key("faults.0.t") is not None


def test_a_simulate_sweep_of_network_delay_runs_where_it_sets_the_pose_delay(tmp_path):
    """Varied with the kind's own delay, network.delay moves nothing; alone, it does."""
    f, out = _scenario(tmp_path, duration=0.5), tmp_path / "sweep"
    assert _sweep(str(f), "--vary", "network.delay=0,0.1", "--out", str(out)) == 0
    assert sorted(r["network.delay"] for r in sw.read_rows(out / sw.RESULTS)) == [0, 0.1]
    both = ["--vary", "network.delay=0,0.1", "--vary", "network.kinds.neighbour_pose.delay=0,0.2"]
    # network.delay is inert beside the kind's own: refused, nothing written
    assert _sweep(str(f), *both, "--out", str(tmp_path / "both")) == 2
    assert not (tmp_path / "both").exists()


def test_a_smaller_grid_into_a_sweep_folder_says_what_it_leaves_out(tmp_path, capsys):
    """results.csv keeps every run a folder has had (a sweep resumes, and may grow);
    the summary covers this grid: the command says that the file holds more."""
    f, out = _scenario(tmp_path, duration=0.5), tmp_path / "sweep"
    assert _sweep(str(f), "--vary", "control.c2=0.4,0.5", "--out", str(out)) == 0
    capsys.readouterr()
    assert _sweep(str(f), "--vary", "control.c2=0.4", "--out", str(out)) == 0
    said = " ".join(capsys.readouterr().err.split())
    assert "also holds 1 run(s) of an earlier grid (e.g. control.c2=0.5__seed=" in said, said
    assert "1 runs: 1 ok" in (out / sw.SUMMARY).read_text()
