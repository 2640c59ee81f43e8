"""report.png drawn in bands by forked workers (zenform/outputs/drawing.py):
the same file as drawn in one process, a fallback that still writes it, and
no worker left behind. Workers are refused in a process that has imported
matplotlib, so they are started here in fresh interpreters."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT, small_raw
from zenform.config.scenario import dump_scenario, parse_scenario
from zenform.law.simulate import simulate
from zenform.outputs.drawing import (
    BANDS,
    WORKER_NICE,
    ReportWorkers,
    WorkerError,
    band_image,
    ink_rows,
    join_bands,
    panels_of,
    receive,
    send,
)
from zenform.outputs.metrics import compute_metrics
from zenform.outputs.png import CHUNK_ROWS, png_bytes, png_from_pieces

# A fresh interpreter: the scenario at argv[1] run, then its report drawn by
# workers into argv[2]. argv[3] "kill": the workers are killed before drawing;
# "stop": they are stopped (SIGSTOP), and the parent gives up on them after 2 s;
# "shared": the loop runs into the trajectory the workers share (no piping).
# Only "stop" waits 2 s: the others wait as the command does (PATIENCE), since
# the tiny run's loop ends before the workers have imported matplotlib, and a
# busy machine may take them over 2 s from there to their bands.
CHILD = textwrap.dedent(
    """
    import os, signal, sys, json, time
    from pathlib import Path
    from zenform.config.scenario import load_scenario
    from zenform.law.simulate import samples, simulate
    from zenform.outputs.drawing import PATIENCE, ReportWorkers
    from zenform.outputs.results import write_results

    sc = load_scenario(Path(sys.argv[1]))
    shared = sys.argv[3] == "shared"
    patience = 2.0 if sys.argv[3] == "stop" else PATIENCE
    workers = ReportWorkers.start(sc, patience=patience, samples=samples(sc) if shared else 0)
    assert workers is not None, "no workers in a fresh interpreter"
    pid = workers._pid
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    end = time.monotonic() + 10  # the worker renices itself first thing
    while os.getpriority(os.PRIO_PROCESS, pid) == mine and time.monotonic() < end:
        time.sleep(0.01)
    nice = os.getpriority(os.PRIO_PROCESS, pid) - mine
    tr = simulate(sc, out=workers.shared)
    assert (tr is workers.shared) == shared
    if sys.argv[3] == "kill":
        os.killpg(pid, signal.SIGKILL)
    if sys.argv[3] == "stop":
        os.killpg(pid, signal.SIGSTOP)
    warnings = []
    write_results(sys.argv[2], tr, sc, workers=workers, warn=warnings.append)
    try:
        os.killpg(pid, 0)
        left = True
    except ProcessLookupError:
        left = False
    print(json.dumps({"warnings": warnings, "left": left, "nice": nice}))
    """
)


def tiny_scenario(tmp_path: Path) -> Path:
    raw = small_raw(n=3, duration=6.0, dt=0.02, obstacles=[[-2.0, 0.0]])
    path = tmp_path / "tiny.toml"
    path.write_text(dump_scenario(parse_scenario(raw)))
    return path


def fresh(code: str, *args: str) -> subprocess.CompletedProcess[str]:
    """`code` run in a fresh interpreter (whose workers are not refused) with
    argv[1:] = args; it must succeed."""
    proc = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    return proc


def told_by(proc: subprocess.CompletedProcess[str]) -> dict:
    """What a fresh interpreter printed last, as JSON."""
    return json.loads(proc.stdout.splitlines()[-1])


def run_child(scenario: Path, out: Path, mode: str) -> dict:
    return told_by(fresh(CHILD, str(scenario), str(out), mode))


def one_process_png(scenario: Path, out: Path) -> bytes:
    from zenform.config.scenario import load_scenario
    from zenform.outputs.report import write_report

    sc = load_scenario(scenario)
    tr = simulate(sc)
    return write_report(tr, sc, out, compute_metrics(tr, sc)).read_bytes()


@pytest.mark.parametrize("mode", ["draw", "shared"])  # the trajectory piped, or shared
def test_workers_write_the_one_process_report_byte_for_byte(tmp_path, mode):
    scenario = tiny_scenario(tmp_path)
    told = run_child(scenario, tmp_path / "run", mode)
    # drawn by the workers, who are gone, and who ran below the loop
    nice = min(WORKER_NICE, 19 - os.getpriority(os.PRIO_PROCESS, 0))
    assert told == {"warnings": [], "left": False, "nice": nice}
    drawn = (tmp_path / "run" / "report.png").read_bytes()
    assert drawn == one_process_png(scenario, tmp_path / "one.png")


@pytest.mark.parametrize(
    ("mode", "why"),
    [("kill", "Broken pipe"), ("stop", "no answer in time")],  # dead; stopped, given up on
)
def test_failed_workers_fall_back_to_the_same_report_and_say_so(tmp_path, mode, why):
    scenario = tiny_scenario(tmp_path)
    told = run_child(scenario, tmp_path / "run", mode)
    assert len(told["warnings"]) == 1, told
    assert "drawn in one process" in told["warnings"][0] and why in told["warnings"][0]
    assert not told["left"]  # killed and reaped, stopped or not
    drawn = (tmp_path / "run" / "report.png").read_bytes()
    assert drawn == one_process_png(scenario, tmp_path / "one.png")


def zenform_command(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """`zenform …` in a fresh interpreter (whose workers are not refused), its
    output in files: its end is the command's own, not that of the last
    process holding its output open (a worker would)."""
    code = "import sys; from launch.cli import main; sys.exit(main(sys.argv[1:]))"
    with open(tmp_path / "stdout", "w+") as out, open(tmp_path / "stderr", "w+") as err:
        proc = subprocess.run(
            [sys.executable, "-c", code, *args], stdout=out, stderr=err, cwd=ROOT, timeout=120
        )
    return subprocess.CompletedProcess(
        proc.args,
        proc.returncode,
        (tmp_path / "stdout").read_text(),
        (tmp_path / "stderr").read_text(),
    )


def left_behind(token: str) -> list[int]:
    """Processes whose command line holds `token`: a forked worker keeps its parent's."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and token in (entry / "cmdline").read_text():
                pids.append(int(entry.name))
        except OSError:  # gone meanwhile
            continue
    return pids


# A fresh interpreter: `zenform` with argv[1:], which says as it loads the
# scenario how many children it has and whether it has imported matplotlib.
SPY = textwrap.dedent(
    """
    import json, os, sys
    import launch.offline as offline
    from launch.cli import main

    seen = {}
    load = offline.load_scenario

    def spy(*args, **kwargs):
        pid = os.getpid()
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            seen["children"] = len(f.read().split())
        seen["matplotlib"] = "matplotlib" in sys.modules
        return load(*args, **kwargs)

    offline.load_scenario = spy
    rc = main(sys.argv[1:])
    print(json.dumps(seen))
    sys.exit(rc)
    """
)


@pytest.mark.skipif(
    not Path(f"/proc/{os.getpid()}/task/{os.getpid()}/children").exists(),
    reason="counts the command's children in /proc (CONFIG_PROC_CHILDREN)",
)
def test_the_command_forks_its_workers_before_it_reads_the_scenario(tmp_path):
    # forked before the scenario is read, told it after (ReportWorkers.begin):
    # the report is still the one-process file, drawn by the workers
    scenario = tiny_scenario(tmp_path)
    out = tmp_path / "run"
    proc = fresh(SPY, "simulate", str(scenario), "--out", str(out))
    seen = told_by(proc)
    assert seen == {"children": 1, "matplotlib": False}  # the lead, and matplotlib is its
    assert "one process" not in proc.stdout + proc.stderr
    assert (out / "report.png").read_bytes() == one_process_png(scenario, tmp_path / "one.png")


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="finds processes in /proc")
@pytest.mark.parametrize("refused", ["scenario", "out"])
def test_a_command_refused_before_its_run_leaves_no_worker(tmp_path, refused):
    # its workers were forked first of all, and wait for a scenario that never comes
    scenario = tiny_scenario(tmp_path)
    out = tmp_path / "stale-run"
    if refused == "scenario":
        scenario.write_text(scenario.read_text().replace("dt = 0.02", 'dt = "fast"'))
        expected = 'scenario.dt = "fast"'
    else:
        out.mkdir()
        (out / "metrics.json").write_text("{}")
        expected = "--force"
    proc = zenform_command(tmp_path, "simulate", str(scenario), "--out", str(out))
    assert proc.returncode == 2 and expected in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr  # no worker's either
    assert left_behind(str(out)) == []  # when the command has ended


# A fresh interpreter, argv[1] the mode:
# "stopped": workers whose lead is stopped at once are begun with a scenario
#   larger than a pipe holds, then handed a piped trajectory larger than one:
#   what failed where, and the sends made after the first failure;
# "no-memfd": a system without memfd (the scenario through an unlinked
#   temporary file): the trajectory is piped, not shared, and the report drawn
#   by the workers into argv[3] from the scenario at argv[2];
# "memfd-fails": memfd_create raises: no workers (the report in one process).
HANDOVER = textwrap.dedent(
    """
    import errno, json, os, signal, sys
    from pathlib import Path
    import zenform.outputs.drawing as drawing
    from zenform.law.simulate import Trajectory, samples, simulate
    from zenform.outputs.metrics import compute_metrics

    mode = sys.argv[1]
    if mode == "stopped":
        sys.path.insert(0, os.getcwd())
        from tests.test_drawing import big_scenario
        import pickle

        sc = big_scenario()
        sends = []
        real_send = drawing.send
        drawing.send = lambda *a, **k: (sends.append(1), real_send(*a, **k))[1]
        workers = drawing.ReportWorkers.start(patience=1.0)
        pid = workers._pid
        os.killpg(pid, signal.SIGSTOP)
        workers.begin(sc)
        told = {"pickled": len(pickle.dumps(sc)), "begin": repr(workers._failed)}
        workers.take(Trajectory.empty(10, sc.n_robots))
        told["take"] = type(workers._failed).__name__
        before = len(sends)
        workers.finish({}, None)
        told["sends after"] = len(sends) - before
        workers.close()
        try:
            os.killpg(pid, 0)
            told["left"] = True
        except ProcessLookupError:
            told["left"] = False
    elif mode == "no-memfd":
        del os.memfd_create
        from zenform.config.scenario import load_scenario

        sc = load_scenario(Path(sys.argv[2]))
        workers = drawing.ReportWorkers.start(sc, samples=samples(sc))
        tr = simulate(sc, out=workers.shared)
        workers.take(tr)
        workers.finish(compute_metrics(tr, sc), None)
        warned = []
        workers.draw(Path(sys.argv[3]), warn=warned.append)
        told = {"shared": workers.shared is not None, "warned": warned}
    else:
        def refuse(*args):
            raise OSError(errno.ENOSYS, "no memfd here")

        os.memfd_create = refuse
        told = {"workers": drawing.ReportWorkers.start() is not None}
    print(json.dumps(told))
    """
)


def big_scenario():
    """A scenario whose pickle is larger than a pipe's 64 kB."""
    obstacles = [[500.0 + 3.0 * i, 500.0] for i in range(1000)]
    raw = small_raw(n=1000, duration=1.0, dt=0.1, obstacles=obstacles)
    raw["robots"]["ring"]["radius"] = 200.0
    raw["robots"]["random_poses"] = {
        "x": [-400.0, -250.0],
        "y": [-300.0, 300.0],
        "min_spacing": 1.5,
    }
    return parse_scenario(raw)


def handover(*args: str) -> dict:
    return told_by(fresh(HANDOVER, *args))


def test_a_stopped_worker_costs_the_parent_one_patience_and_is_killed():
    told = handover("stopped")
    assert told["pickled"] > 65536  # more than a pipe holds: it goes through the file
    assert told["begin"] == "None"  # begun though the lead reads nothing
    assert told["take"] == "WorkerError"  # the piped trajectory: given up after patience
    assert told["sends after"] == 0  # and not waited on again
    assert told["left"] is False


def test_without_memfd_the_trajectory_is_piped_and_the_report_the_same(tmp_path):
    scenario = tiny_scenario(tmp_path)
    told = handover("no-memfd", str(scenario), str(tmp_path / "report.png"))
    assert told == {"shared": False, "warned": []}
    drawn = (tmp_path / "report.png").read_bytes()
    assert drawn == one_process_png(scenario, tmp_path / "one.png")


def test_no_memfd_to_be_had_is_no_workers():
    assert handover("memfd-fails") == {"workers": False}


# A fresh interpreter: workers started for the scenario at argv[1], each CPU
# set they keep to while the loop runs (the lead's, and its copy's once it has
# forked it) and once the trajectory is taken, then the report at argv[2].
AFFINITY = textwrap.dedent(
    """
    import json, os, sys, time
    from pathlib import Path
    from zenform.config.scenario import load_scenario
    from zenform.law.simulate import samples, simulate
    from zenform.outputs.drawing import ReportWorkers, _children
    from zenform.outputs.metrics import compute_metrics

    sc = load_scenario(Path(sys.argv[1]))
    workers = ReportWorkers.start(sc, samples=samples(sc))
    pid = workers._pid
    end = time.monotonic() + 60  # the lead forks its copy once the frame is built
    while not _children(pid) and time.monotonic() < end:
        time.sleep(0.01)
    (copy,) = _children(pid)
    cpus = lambda p: sorted(os.sched_getaffinity(p))
    loop = [cpus(pid), cpus(copy)]
    tr = simulate(sc, out=workers.shared)
    workers.take(tr)
    after = [cpus(pid), cpus(copy)]
    workers.finish(compute_metrics(tr, sc), None)
    workers.draw(Path(sys.argv[2]), warn=print)
    print(json.dumps({"all": cpus(0), "loop": loop, "after": after}))
    """
)


@pytest.mark.skipif(
    not hasattr(os, "sched_getaffinity")
    or len(os.sched_getaffinity(0)) < 2
    or not Path(f"/proc/{os.getpid()}/task/{os.getpid()}/children").exists(),
    reason="CPU affinity is Linux's, needs two CPUs to keep one off, and the "
    "test finds the lead's copy in /proc (CONFIG_PROC_CHILDREN)",
)
def test_workers_keep_off_one_cpu_until_the_loop_ends(tmp_path):
    scenario = tiny_scenario(tmp_path)
    proc = fresh(AFFINITY, str(scenario), str(tmp_path / "report.png"))
    assert proc.stdout.splitlines()[:-1] == []  # drawn by the workers, not in one process
    told = told_by(proc)
    every = told["all"]
    assert told["loop"] == [every[1:], every[1:]]  # the lowest left to the loop
    assert told["after"] == [every, every]
    assert (tmp_path / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_workers_where_matplotlib_is_loaded_already():
    import matplotlib  # noqa: F401  (the test process has drawn reports)

    assert ReportWorkers.start(paper()) is None


def paper():
    from zenform.config.scenario import load_scenario

    return load_scenario(ROOT / "scenarios" / "paper.toml")


def test_bands_cover_every_panel_once():
    for rows, bands in BANDS.items():
        panels = [i for band in bands for i in sorted(panels_of(band))]
        assert panels == list(range(3 * rows))


def image(h: int, painted: list[tuple[int, int]], w: int = 4) -> np.ndarray:
    im = np.full((h, w, 4), 255, dtype=np.uint8)
    for a, b in painted:
        im[a:b, :, :3] = (np.arange(a, b) % 200)[:, None, None]  # rows told apart
    return im


def joined_png(shape: tuple[int, ...], bands: list) -> bytes:
    return png_from_pieces(shape[1], shape[0], 3, join_bands(shape, bands), 100.0, "zenform")


# (image height, each band's painted row spans): bands whose rows fill chunks of
# the stream or none, ending on a chunk's edge or within one, the image's last
# chunk short (300 rows) or whole (256), a margin of white chunks between them
@pytest.mark.parametrize(
    ("h", "spans"),
    [
        (20, [[(2, 5), (9, 10)], [(12, 18)]]),
        (300, [[(2, 5), (9, 140)], [(150, 290)]]),
        (256, [[(0, CHUNK_ROWS)], [(CHUNK_ROWS, 256)]]),
        (300, [[(3, 70)], [(200, 300)]]),
        (300, [[(10, 20)], [(64, 128)], [(129, 131)]]),
    ],
)
def test_joined_bands_are_the_one_pass_file(h, spans):
    whole = image(h, [s for band in spans for s in band])
    bands = [band_image(image(h, band)) for band in spans]
    assert joined_png(whole.shape, bands) == png_bytes(whole, 100.0, "zenform")
    owned = [k for b in bands for k in b.pieces]
    assert len(owned) == len(set(owned))  # a chunk is deflated by one band at most


def test_a_band_image_deflates_only_the_chunks_its_rows_fill():
    band = band_image(image(300, [(10, 200)]))
    assert (band.top, band.stop) == (10, 200)
    # chunks [64, 128) and [128, 192) lie within rows 10-199; the rest is loose
    assert sorted(band.pieces) == [1, 2]
    assert [(r, len(rows)) for r, rows in band.loose] == [(10, 54), (192, 8)]


def test_bands_whose_ink_meets_are_refused():
    top, bottom = image(20, [(2, 12)]), image(20, [(10, 18)])
    with pytest.raises(WorkerError, match="band 0 paints down to row 11, band 1 from 10"):
        join_bands(top.shape, [band_image(top), band_image(bottom)])
    with pytest.raises(WorkerError, match="band 1 is blank"):
        join_bands(top.shape, [band_image(top), band_image(image(20, []))])
    assert ink_rows(image(5, [])) is None and band_image(image(5, [])) is None
    clear = image(20, [(2, 12)])
    clear[3, 1, 3] = 0
    with pytest.raises(WorkerError, match="transparent"):
        band_image(clear)


def test_arrays_cross_the_pipe_whole():
    sc = paper()
    tr = simulate(sc, steps=300)
    r, w = os.pipe()
    got: list[object] = []
    reader = threading.Thread(target=lambda: got.append(receive(r)))
    reader.start()
    try:
        send(w, (tr, {"a": 1}))
    finally:
        os.close(w)
        reader.join(timeout=30)
        os.close(r)
    back, extra = got[0]
    assert extra == {"a": 1}
    for f in tr.FIELDS:
        a, b = getattr(back, f), getattr(tr, f)
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), f


def _latency(n: int, duration: float) -> dict:
    """A latency.json of a realtime run with a few samples of everything."""
    from zenform.nodes.world.latency import Latency

    lat = Latency(n, duration)
    rng = np.random.default_rng(7)
    for k in range(200):
        t = duration * k / 200
        lat.add(k % n, 0.002 + 0.01 * rng.random(), t)
        lat.telemetry({"pose_age_ms": 5 + 20 * rng.random(), "poses_sent": k}, k % n, t, t)
    summaries = {i: {"summary": True, "clock_measured": True} for i in range(n)}
    return lat.report(
        summaries, mode="realtime", speed=1.0, settings={}, dropped={}, step_timeouts=0,
        watchdog_stops=0,
    )  # fmt: skip


@pytest.mark.parametrize("rows", [4, 6])
def test_a_band_painted_ahead_of_its_metrics_is_the_one_pass_band(rows):
    """Workers paint what the metrics do not change while they are computed, and
    the text cell, the latency rows and the suptitle over it after: every band's
    pixels are those of one pass (the 6-row report of a distributed run too)."""
    from zenform.outputs.drawing import BANDS, paint_ahead, paint_rest, panels_of
    from zenform.outputs.report import Report

    sc = parse_scenario(small_raw(n=3, duration=2.0, dt=0.02, obstacles=[[1.0, 2.0]]))
    tr = simulate(sc)
    metrics = compute_metrics(tr, sc)
    latency = _latency(3, sc.duration) if rows == 6 else None
    for band in BANDS[rows]:
        only = panels_of(band)
        ahead = Report(sc, rows=rows)
        ahead.show_only(only)
        ahead.add_trajectory(tr, only=only)
        late = paint_ahead(ahead, only)
        assert late or 0 in only  # the text cell, latency rows or suptitle come after
        ahead.add_metrics(metrics, latency, only=only)
        paint_rest(ahead, only, late)
        one = Report(sc, rows=rows)
        one.add_trajectory(tr, only=only)
        one.add_metrics(metrics, latency, only=only)
        one.show_only(only)
        one.fig.canvas.draw()
        a = np.asarray(ahead.fig.canvas.buffer_rgba())
        b = np.asarray(one.fig.canvas.buffer_rgba())
        assert a.shape == b.shape and np.array_equal(a, b), (rows, band)
