"""The result files' size and content: run.rrd bytes per robot-second, the
distributed view against `zenform simulate --rrd`, latency distributions,
damaged recordings."""

from __future__ import annotations

import re
import threading
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import small_raw
from zenform.config.scenario import Scenario, parse_scenario
from zenform.law.simulate import simulate
from zenform.nodes.world.view import LiveView

rr_chunk = pytest.importorskip("rerun.chunk")
from zenform.outputs.rerun_log import (  # noqa: E402
    RUNTIME_SERIES,
    TIMELINE,
    TRAJECTORY_SERIES,
    RerunLogger,
    new_recording_id,
)


def _scenario(n: int, duration: float) -> Scenario:
    return parse_scenario(small_raw(n=n, duration=duration, dt=0.01, obstacles=[[-2.0, 0.5]]))


def _live_run(sc: Scenario, path: Path, frame_by_frame: bool = False) -> None:
    """What worldsim logs of a run: its LiveView at the real 0.1 s period, fed the
    reference simulator's samples and the telemetry an agent would send.
    `frame_by_frame`: as for a live viewer, each frame's geometry as it comes."""
    tr = simulate(sc)
    log = RerunLogger(new_recording_id(), save_path=path)
    log.live = frame_by_frame or log.live
    view = LiveView(log, sc)
    view.start()
    for k in range(tr.t.size):
        tel = [
            {"E_x": 0.1 * i, "E_y": -0.1, "e_theta": 0.0, "pose_age_ms": 5.0 + k % 7}
            for i in range(sc.n_robots)
        ]
        cmd = np.column_stack([tr.v[k], tr.w[k]])
        view.frame(k, tr.pose[k], tr.desired[k], tr.frozen[k], cmd, tr.leader[k], tel)
    view.close()


def _entities(path: Path) -> set[str]:
    """Entity paths with data in an .rrd, trail pieces folded into trail/#."""
    reader = rr_chunk.RrdReader(path)
    store = reader.recordings()[0]
    return {re.sub(r"/trail/\d+$", "/trail/#", c.entity_path) for c in reader.stream(store=store)}


def test_live_view_rrd_at_most_10_kb_per_robot_second(tmp_path: Path) -> None:
    n, duration = 4, 20.0
    sc = _scenario(n, duration)
    path = tmp_path / "worldsim.rrd"
    _live_run(sc, path)
    per_robot_second = path.stat().st_size / (n * duration)
    print(f"run.rrd: {path.stat().st_size} B, {per_robot_second:.0f} B per robot-second")
    assert per_robot_second <= 10_000
    # and it holds what a viewer shows: every robot's geometry, trail and series
    entities = _entities(path)
    for i in range(n):
        for part in ("body", "range", "heading", "desired", "trail/#"):
            assert f"/world/robots/{i}/{part}" in entities
        for name in (*TRAJECTORY_SERIES, *RUNTIME_SERIES):
            assert f"/robots/{i}/series/{name}" in entities


def _rows(path: Path) -> dict[tuple[str, str], list[tuple[int, str]]]:
    """Every (entity, component) of an .rrd: its logged values with their sim
    time, sorted (static ones at time -1); nulls (not logged there) left out."""
    reader = rr_chunk.RrdReader(path)
    out: dict[tuple[str, str], list[tuple[int, str]]] = {}
    for c in reader.stream(store=reader.recordings()[0]):
        b = c.to_record_batch()
        names = b.schema.names
        times = b.column(TIMELINE).cast("int64").to_pylist() if TIMELINE in names else None
        for name in names:
            if name == TIMELINE or ":" not in name or c.entity_path.startswith("/__"):
                continue
            rows = out.setdefault((c.entity_path, name), [])
            for r, value in enumerate(b.column(name).to_pylist()):
                if value is not None:
                    rows.append((-1 if times is None else times[r], repr(value)))
    return {k: sorted(v) for k, v in out.items() if v}


def test_a_recorded_view_sends_its_frames_in_columns_with_the_same_rows(tmp_path: Path) -> None:
    """Without a live viewer, worldsim's view sends a chunk's frames at once
    (RerunLogger.log_frames): every entity then holds the same values at the
    same times as when each frame is logged as it comes, freezes included."""
    sc = _scenario(3, 30.0)
    batched, frames = tmp_path / "batched.rrd", tmp_path / "frames.rrd"
    _live_run(sc, batched)
    _live_run(sc, frames, frame_by_frame=True)
    a, b = _rows(batched), _rows(frames)
    assert a.keys() == b.keys()
    for key in a:
        assert a[key] == b[key], key
    colours = [v for (path, name), v in a.items() if path.endswith("/body") and "colors" in name]
    assert any(len({value for _, value in v}) > 1 for v in colours)  # a freeze was drawn


def test_distributed_view_and_simulate_rrd_share_entity_paths(tmp_path: Path) -> None:
    sc = _scenario(3, 3.0)
    live = tmp_path / "live.rrd"
    _live_run(sc, live)
    offline = tmp_path / "simulate.rrd"
    with RerunLogger(new_recording_id(), save_path=offline) as log:
        log.log_trajectory(simulate(sc), sc)
    runtime = {f"/robots/{i}/series/{name}" for i in range(3) for name in RUNTIME_SERIES}
    live_paths, offline_paths = _entities(live), _entities(offline)
    assert offline_paths == live_paths - runtime
    assert runtime <= live_paths
    # both carry a blueprint: the distributed one adds the runtime series' tabs
    for path in (live, offline):
        assert len(rr_chunk.RrdReader(path).blueprints()) == 1


def test_report_names_a_damaged_chunk_and_marks_its_gap(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    from zenform.config.settings import RunSettings
    from zenform.nodes.inproc import run_inproc

    sc = _scenario(3, 6.0)
    run_inproc(sc, RunSettings(mode="lockstep"), tmp_path)
    chunks = sorted((tmp_path / "record").glob("chunk-*.npz"))
    assert len(chunks) >= 3  # a damaged chunk with readable ones on both sides
    with np.load(chunks[1]) as z:
        lost = z["t"].copy()
    chunks[1].write_bytes(chunks[1].read_bytes()[:100])  # cut short: unreadable
    (tmp_path / "trajectory.npz").unlink()  # as when worldsim died: report stitches record/
    before = json.loads((tmp_path / "metrics.json").read_text())
    assert "record_gaps" not in before

    p = subprocess.run(
        [sys.executable, "-m", "launch.cli", "report", str(tmp_path), "--no-report"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    said = " ".join((p.stdout + p.stderr).split())
    assert f"{chunks[1].name} unreadable: {lost.size} samples missing" in said
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["record_damaged_chunks"] == [chunks[1].name]
    assert metrics["record_missing_samples"] == lost.size
    np.testing.assert_allclose(metrics["record_gaps"], [[lost[0], lost[-1]]], atol=1e-9)
    assert metrics["samples"] == sc.n_steps - lost.size


def test_histogram_bins_round_trip_and_reject_bad_input() -> None:
    from zenform.outputs.histogram import Histogram, bin_edges

    h = Histogram()
    samples = np.array([0.0, 2e-3, 2e-3, 5e-3, 0.1, 0.1, 0.1])  # s
    for x in samples:
        h.add(float(x))
    bins = h.bins()
    assert sum(bins["count"]) == samples.size and len(bins["index"]) == 4  # non-empty only
    lower, upper, count = bin_edges(bins)
    for x in samples * 1e3:  # every sample lies in a bin holding it, in ms
        k = np.flatnonzero((lower <= x) & (x <= upper))
        assert k.size == 1 and count[k[0]] == np.count_nonzero(samples * 1e3 == x)
    assert np.all(upper / np.where(lower > 0, lower, upper / 1.01) <= 1.01 + 1e-12)
    with pytest.raises(ValueError, match="expected lo"):
        bin_edges({"lo": 1e-3, "ratio": 1.01, "index": [1, 2], "count": [1]})
    with pytest.raises(ValueError, match="expected lo"):
        bin_edges({"index": "x"})


def test_latency_json_keeps_distributions_and_report_draws_them(tmp_path: Path) -> None:
    import json

    from zenform.config.settings import RunSettings
    from zenform.nodes.inproc import run_inproc
    from zenform.outputs.histogram import bin_edges
    from zenform.outputs.report import LATENCY_TITLES, OVER_TIME_TITLES, build_figure
    from zenform.outputs.results import read_latency

    raw = small_raw(n=3, duration=3.0, dt=0.02)
    sc = parse_scenario(raw)
    run_inproc(sc, RunSettings(mode="realtime", speed=4.0), tmp_path)
    lat = json.loads((tmp_path / "latency.json").read_text())
    dist = lat["distributions"]
    _, upper, count = bin_edges(dist["sense_act_ms"])
    assert count.sum() == lat["sense_act_ms"]["count"] > 0
    assert upper[-1] >= lat["sense_act_ms"]["max"]  # the largest sample is binned
    per_robot = [bin_edges(a["sense_act_ms_bins"])[2].sum() for a in lat["agents"].values()]
    assert sum(per_robot) == count.sum()
    for key in ("pose_age_ms", "pose_age_sim_ms"):  # each agent's share of the run's
        per_agent = [bin_edges(a[f"{key}_bins"])[2] for a in lat["agents"].values()]
        assert all(c.sum() > 0 for c in per_agent)
        assert sum(c.sum() for c in per_agent) == bin_edges(dist[key])[2].sum()
    ages = bin_edges(dist["pose_age_ms"])[2]
    assert ages.sum() > 0 and "worldsim's" in dist["pose_age_ms"]["clock"]
    # realtime counts its losses from the senders' seq: on a perfect network none
    assert lat["lost_total"] == 0
    assert lat["worldsim_lost"]["per_kind"] == {"command": 0, "leader": 0}
    assert all(
        a["lost"]["total"] == 0 and "pose" in a["lost"]["per_kind"] for a in lat["agents"].values()
    )
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["lost_messages"] == 0 and m["lost_per_link"] == {}
    assert m["lost_per_kind"] == {"command": 0, "leader": 0, "odom": 0, "pose": 0}

    fig = build_figure(simulate(sc), sc, None, read_latency(tmp_path))
    titles = [ax.get_title(loc="left") for ax in fig.axes]
    assert list(LATENCY_TITLES) == titles[12:14]
    sense_act = fig.axes[12]
    assert sense_act.get_xscale() == "log" and sense_act.patches  # the histogram's stairs
    assert "worldsim's clock" in fig.axes[13].get_xlabel()
    assert "agents.<i>.clock" in fig.axes[14].texts[0].get_text()
    assert len(build_figure(simulate(sc), sc).axes) == 12  # no latency.json: the paper's grid
    # and both over the run: the same samples per bin of the run's time
    over = lat["over_time"]
    assert over["bin_s"] == 1.0
    for key, hist in (("sense_act_ms", dist["sense_act_ms"]), ("pose_age_ms", dist["pose_age_ms"])):
        s = over[key]
        assert sum(s["count"]) == sum(hist["count"]) > 0, key
        assert s["t_s"] == sorted(set(s["t_s"])) and s["t_s"][0] >= 0.0 and s["t_s"][-1] < 3.0
        assert all(a <= b <= c for a, b, c in zip(s["p50"], s["p99"], s["max"], strict=True))
    assert max(over["sense_act_ms"]["max"]) == pytest.approx(lat["sense_act_ms"]["max"])
    assert [fig.axes[i].get_title(loc="left") for i in (15, 16)] == list(OVER_TIME_TITLES)
    stairs = [a for a in fig.axes[15].patches if a.get_label() in ("p50", "p99", "max")]
    assert len(stairs) == 3 and not fig.axes[17].axison
    # every agent measured its clock offset: no age is raw
    assert dist["pose_age_ms"]["raw_agents"] == []
    assert all(a["pose_age_ms"]["clock"] == "worldsim's" for a in lat["agents"].values())


def test_ages_of_an_agent_whose_clock_was_not_measured_are_labelled_raw() -> None:
    """Across hosts an age compares two clocks: corrected where the agent measured
    its offset to worldsim, and said to be raw wherever it did not."""
    from zenform.nodes.world.latency import Latency
    from zenform.outputs.report import build_figure

    sc = parse_scenario(small_raw(n=3, duration=0.2, dt=0.02))
    summaries = {
        0: {"clock_measured": True, "pose_age_ms_p50": 3.0},
        1: {"clock_measured": False, "pose_age_ms_p50": 900.0},  # no worldsim answered
        2: {"computes": 5},  # an outside agent's summary: it says nothing of its clock
    }
    lat = Latency(3, sc.duration).report(
        summaries, mode="realtime", speed=1.0, settings={}, dropped={}, step_timeouts=0,
        watchdog_stops=0,
    )  # fmt: skip
    assert [lat["agents"][str(i)]["pose_age_ms"]["clock"] for i in range(3)] == [
        "worldsim's",
        "raw",
        "raw",
    ]
    ages = lat["distributions"]["pose_age_ms"]
    assert ages["raw_agents"] == [1, 2] and "raw for the agents in raw_agents" in ages["clock"]
    fig = build_figure(simulate(sc), sc, None, lat)
    assert "raw for agents 1, 2" in fig.axes[13].get_xlabel()
    assert "raw for agents 1, 2" in fig.axes[14].texts[0].get_text()


def test_a_lockstep_run_s_injected_delay_shows_in_its_pose_ages_and_report(tmp_path: Path) -> None:
    """Its wall-clock ages said only how fast the run went (4.1 ms at p50, p99
    and max under a 0.2 s delay): the simulation-time ones say the delay."""
    import json

    from zenform.config.settings import RunSettings
    from zenform.nodes.inproc import run_inproc
    from zenform.outputs.histogram import bin_edges
    from zenform.outputs.report import LOCKSTEP_AGE_TITLE, build_figure
    from zenform.outputs.results import read_latency

    raw = small_raw(n=3, duration=1.0, dt=0.02)
    raw["network"] = {"kinds": {"neighbour_pose": {"delay": 0.2}}}
    sc = parse_scenario(raw)
    run_inproc(sc, RunSettings(mode="lockstep"), tmp_path)
    lat = json.loads((tmp_path / "latency.json").read_text())
    lower, upper, count = bin_edges(lat["distributions"]["pose_age_sim_ms"])
    # every pose used is 10 steps old; the first 10 steps used none, and say no age
    assert count.sum() > 0 and 200.0 / 1.02 < lower[0] <= 200.0 <= upper[-1] < 200.0 * 1.02
    assert lat["pose_age_sim_ms_p99_max_over_agents"] == pytest.approx(200.0, rel=0.02)
    fig = build_figure(simulate(sc), sc, None, read_latency(tmp_path))
    assert fig.axes[13].get_title(loc="left") == LOCKSTEP_AGE_TITLE
    assert "simulation time" in fig.axes[13].get_xlabel()
    lo, hi = fig.axes[13].get_xlim()  # one bin: a spike within a decade, not a block
    assert lo < 200.0 < hi and hi / lo == pytest.approx(10.0) and fig.axes[13].collections
    assert "ms of sim time]: 200" in fig.axes[14].texts[0].get_text()


def test_latency_ticks_are_plain_numbers_that_do_not_overlap() -> None:
    """The distribution panels' log axes over one or two decades (the usual
    sense→act span) and over five: labels as plain numbers, none overlapping
    its neighbour (the default's 2×10⁰, 3×10⁰, ... did)."""
    import itertools

    from matplotlib.figure import Figure

    from zenform.outputs.canvas import Canvas
    from zenform.outputs.report import _panel_distribution

    for lo, hi in ((1.5, 64.0), (5.0, 9.0), (1e-3, 50.0)):
        ratio = 1.01
        first, last = (int(np.log(x / 1e-3) / np.log(ratio)) for x in (lo, hi))
        k = np.arange(first, last)
        bins = {"lo": 1e-3, "ratio": ratio, "index": k.tolist(), "count": [1] * k.size}
        fig = Figure(figsize=(5.4, 4.5), dpi=100)
        Canvas(fig)  # the report's
        ax = fig.add_subplot()
        _panel_distribution(ax, "sense→act", bins, "ms")
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        labels = [t for t in ax.get_xticklabels() + ax.get_xticklabels(minor=True) if t.get_text()]
        assert labels and not any("times" in t.get_text() for t in labels), (lo, hi)
        boxes = sorted((t.get_window_extent(renderer) for t in labels), key=lambda b: b.x0)
        assert all(a.x1 <= b.x0 for a, b in itertools.pairwise(boxes)), (lo, hi)


class _Viz:
    """A RerunLogger's calls, as the live view makes them: name, thread, args.
    `hold` (set by a test) keeps the view's thread in its first call."""

    def __init__(self, fail_on: str | None = None) -> None:
        self.calls: list[tuple[str, int, tuple]] = []
        self.fail_on = fail_on
        self.hold = threading.Event()
        self.hold.set()
        self.closed = False

    def __getattr__(self, name: str):
        def call(*args, **kwargs):
            self.hold.wait(30)
            self.calls.append((name, threading.get_ident(), args))
            if name == self.fail_on:
                raise OSError("disk full")

        return call

    def close(self) -> None:
        self.closed = True


def _feed(view: LiveView, sc: Scenario, steps: int) -> None:
    n = sc.n_robots
    tel = [{"E_x": 0.0, "E_y": 0.0, "pose_age_ms": 1.0} for _ in range(n)]
    for k in range(steps):
        pose = np.column_stack([np.full(n, 0.01 * k), np.zeros(n), np.zeros(n)])
        view.frame(k, pose, pose, np.zeros(n, bool), np.zeros((n, 2)), np.zeros(3), tel)
        if k == 25:
            view.event(k * sc.dt, "collision", {"robot": 1})


def test_the_live_view_works_off_the_stepping_thread_and_shows_every_frame_in_order():
    sc = _scenario(3, 1.0)
    viz = _Viz()
    view = LiveView(viz, sc)
    view.start()
    _feed(view, sc, 60)
    view.close()
    assert viz.closed
    assert {thread for _, thread, _ in viz.calls} == {viz.calls[0][1]} != {threading.get_ident()}
    robots = [args for name, _, args in viz.calls if name == "log_robots"]
    assert [a[0] for a in robots] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    # each frame's copy of the poses, not the arrays worldsim went on to change
    assert [a[1][0, 0] for a in robots] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    names = [name for name, _, _ in viz.calls]
    assert names[:2] == ["log_static_world", "send_blueprint"]
    event = names.index("log_event")  # between the frames of t = 0.2 and 0.3 s, as sent
    assert names[:event].count("log_robots") == 3
    assert view.dropped_frames == 0 and view.error is None


def test_a_failing_live_view_stops_showing_and_never_stops_the_run(capsys):
    sc = _scenario(2, 1.0)
    viz = _Viz(fail_on="log_robots")
    view = LiveView(viz, sc)
    view.start()
    _feed(view, sc, 60)  # frame() never raises: the failure is the view's thread's
    view.close()
    assert viz.closed and view.error == "OSError: disk full"
    assert [name for name, _, _ in viz.calls].count("log_robots") == 1  # then drained unshown
    assert "live view: stopped showing (OSError: disk full)" in capsys.readouterr().err


def test_a_live_view_that_falls_behind_drops_frames_and_counts_them(monkeypatch, capsys):
    import zenform.nodes.world.view as view_module

    monkeypatch.setattr(view_module, "MAX_PENDING", 4)
    sc = _scenario(2, 1.0)
    viz = _Viz()
    viz.hold.clear()  # the view's thread waits in its first call (the static world)
    view = LiveView(viz, sc)
    view.start()
    _feed(view, sc, 100)  # 10 frames and an event (at 0.25 s) for a queue of 4
    assert view.dropped_frames == 7  # frames 0-0.2 s and the event fill it; events are kept
    viz.hold.set()
    view.close()
    robots = [args for name, _, args in viz.calls if name == "log_robots"]
    assert [a[0] for a in robots] == pytest.approx([0.0, 0.1, 0.2])
    assert [name for name, _, _ in viz.calls].count("log_event") == 1
    assert "live view: 7 frames dropped (behind)" in capsys.readouterr().err


def test_a_report_that_cannot_be_drawn_costs_no_other_file(tmp_path: Path, monkeypatch) -> None:
    """worldsim died drawing the report of a run a forged leader state had
    reached (1e308 in `desired`): the figure's failure is said, and the
    metrics and the trajectory are written all the same."""
    import zenform.outputs.report as report
    from zenform.outputs.results import write_results

    def fails(*args: object, **kwargs: object) -> None:
        raise OverflowError("cannot convert float infinity to integer")

    monkeypatch.setattr(report, "write_report", fails)
    sc = _scenario(2, 0.5)
    said: list[str] = []
    write_results(tmp_path, simulate(sc), sc, warn=said.append)
    assert {"metrics.json", "trajectory.npz"} <= {p.name for p in tmp_path.iterdir()}
    assert not (tmp_path / "report.png").exists()
    assert said == [
        "report.png not drawn (OverflowError: cannot convert float infinity to integer); "
        f"zenform report {tmp_path} draws it from the folder"
    ]


def test_over_time_keeps_each_bin_s_percentiles_of_its_samples() -> None:
    from zenform.nodes.world.latency import OverTime, over_time_bin

    assert over_time_bin(60.0) == 1.0 and over_time_bin(1000.0) == 4.0
    over = OverTime(1.0)
    for k in range(100):  # bin 0: 1..100 ms
        over.add(0.5, (k + 1) * 1e-3)
    over.add(2.2, 0.5)  # bin 2: one sample; bin 1 had none
    over.add(1.9, 0.25)  # of an earlier time than the open bin's: joins it
    over.add(2.5, float("nan"))  # ignored, as the histograms ignore it
    assert over.series() == {
        "t_s": [0.0, 2.0],
        "p50": [50.0, 250.0],
        "p99": [99.0, 500.0],
        "max": [100.0, 500.0],
        "count": [100, 2],
    }
    assert OverTime(1.0).series() == {"t_s": [], "p50": [], "p99": [], "max": [], "count": []}


def test_the_text_cell_lists_the_figures_not_the_loss_tables() -> None:
    """metrics.json's lost_per_link is a table of every link (hundreds on a
    lossy run): as a line of the text cell it ran off the figure."""
    from zenform.outputs.report import build_figure

    sc = parse_scenario(small_raw(n=3, duration=0.2, dt=0.02))
    metrics = {"collisions": 0, "lost_per_link": {f"pose:{i}->0": i for i in range(300)}}
    text = build_figure(simulate(sc), sc, metrics).axes[11].texts[0].get_text()
    assert "collisions" in text and "lost_per_link" not in text and "pose:" not in text
