"""zenform.outputs.rerun_log: write .rrd files and read them back with rerun.chunk.RrdReader.

rerun 0.41 has no `rerun.dataframe` module any more (its load_recording /
Recording API was deprecated in 0.32 and removed); `rerun.chunk.RrdReader`
lists the stores of a file (kind, application id, recording id) and streams
its chunks as Arrow record batches, which is what these tests inspect.
No viewer is ever spawned.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from tests.conftest import small_raw
from zenform.config.scenario import Scenario, parse_scenario
from zenform.law.simulate import Trajectory, simulate
from zenform.outputs.rerun_log import (
    APPLICATION_ID,
    FROZEN_COLOR,
    TIMELINE,
    TRAJECTORY_SERIES,
    RerunLogger,
    new_recording_id,
)

rr_chunk = pytest.importorskip("rerun.chunk")


class Rrd:
    """The recording store of an .rrd file: temporal and static rows by entity path."""

    def __init__(self, path: Path) -> None:
        reader = rr_chunk.RrdReader(path)
        recs = reader.recordings()
        assert len(recs) == 1, recs
        self.store = recs[0]
        self.blueprints = reader.blueprints()
        self.batches: dict[str, list[pa.RecordBatch]] = defaultdict(list)
        self.statics: dict[str, list[pa.RecordBatch]] = defaultdict(list)
        self.timelines: set[str] = set()
        for c in reader.stream(store=self.store):
            (self.statics if c.is_static else self.batches)[c.entity_path].append(
                c.to_record_batch()
            )
            self.timelines.update(c.timeline_names)

    @property
    def recording_id(self) -> str:
        return self.store.recording_id

    def rows(self, path: str) -> int:
        """Temporal rows (on sim_time) of an entity."""
        return sum(b.num_rows for b in self.batches[path])

    def column(self, path: str, name: str) -> list[Any]:
        """A temporal column of an entity, rows in sim_time order."""
        return self.table(path).sort_by(TIMELINE).column(name).to_pylist()

    def table(self, path: str) -> pa.Table:
        """An entity's temporal rows; a component missing from a chunk is null there."""
        tables = [pa.Table.from_batches([b]) for b in self.batches[path]]
        return pa.concat_tables(tables, promote_options="default")

    def static(self, path: str, name: str) -> Any:
        """The latest static value of a component (None if never logged)."""
        vals = [b.column(name)[0].as_py() for b in self.statics[path] if name in b.schema.names]
        return vals[-1] if vals else None

    def times(self, path: str) -> np.ndarray:
        """sim_time of an entity's rows, seconds, sorted."""
        ns = self.table(path).column(TIMELINE).cast(pa.int64()).to_numpy()
        return np.sort(ns) * 1e-9


def tiny_scenario() -> Scenario:
    raw = small_raw(n=3, duration=2.0, dt=0.01, obstacles=[[-2.0, 0.5]])
    raw["scenario"]["name"] = "tiny"
    return parse_scenario(raw)


@pytest.fixture(scope="module")
def tiny() -> tuple[Scenario, Trajectory]:
    sc = tiny_scenario()
    return sc, simulate(sc)


def test_log_trajectory_reads_back(tmp_path: Path, tiny: tuple[Scenario, Trajectory]) -> None:
    sc, tr = tiny
    rid = new_recording_id()
    path = tmp_path / "run.rrd"
    with RerunLogger(rid, save_path=path) as log:
        log.log_trajectory(tr, sc, every=10)
    assert path.stat().st_size > 10_000

    rrd = Rrd(path)
    assert rrd.recording_id == rid
    assert rrd.store.application_id == APPLICATION_ID
    assert len(rrd.blueprints) == 1  # the default blueprint rides along
    assert rrd.timelines == {TIMELINE}  # wall clock off: sim_time only

    k = tr.t.size  # 200 samples
    g = np.arange(0, k, 10)
    for i in range(sc.n_robots):
        for part in ("body", "range", "heading", "desired", "trail/0"):
            assert rrd.rows(f"/world/robots/{i}/{part}") > 0, (i, part)
        pos = rrd.column(f"/world/robots/{i}/body", "Points2D:positions")
        moved = [p is not None for p in pos]
        assert sum(moved) == g.size
        # plus a row of colours wherever the freeze flag changes (and at the start)
        fz = tr.frozen[g, i]
        changes = 1 + int(np.count_nonzero(fz[1:] != fz[:-1]))
        assert rrd.rows(f"/world/robots/{i}/body") == g.size + changes
        colors = [c[0] for c in rrd.column(f"/world/robots/{i}/body", "Points2D:colors") if c]
        assert [c == FROZEN_COLOR for c in colors] == [
            bool(fz[0]),
            *[bool(f) for f in fz[1:][fz[1:] != fz[:-1]]],
        ]
        pos = np.array([p for p in pos if p is not None])
        np.testing.assert_allclose(pos[:, 0], tr.pose[g, i, :2], atol=1e-5)
        times = rrd.times(f"/world/robots/{i}/body")
        np.testing.assert_allclose(np.unique(times), tr.t[g], atol=1e-9)
        for name in TRAJECTORY_SERIES:
            entity = f"/robots/{i}/series/{name}"
            assert rrd.rows(entity) == g.size, entity
        v = np.array(rrd.column(f"/robots/{i}/series/v", "Scalars:scalars"))[:, 0]
        np.testing.assert_allclose(v, tr.v[g, i])
    assert rrd.rows("/world/leader/body") == g.size
    assert tr.frozen[g].any()  # robot 2 freezes, so its colour rows above are checked

    # styling and the world are static
    assert rrd.static("/world/robots/1/body", "Points2D:radii") == [pytest.approx(sc.radius[1])]
    assert rrd.static("/world/robots/1/body", "Points2D:labels") == ["robot 1"]
    assert rrd.static("/world/robots/1/range", "Ellipses2D:half_sizes") == [
        [pytest.approx(sc.range[1])] * 2
    ]
    assert not rrd.batches["/world/obstacles/body"] and not rrd.batches["/world/obstacles/range"]
    obstacles = rrd.static("/world/obstacles/body", "Points2D:positions")
    np.testing.assert_allclose(obstacles, sc.obstacles)
    half = rrd.static("/world/obstacles/range", "Ellipses2D:half_sizes")
    np.testing.assert_allclose(half, [[sc.obstacle_range[0]] * 2])
    assert rrd.static("/__properties", "RecordingInfo:name") == ["zenform tiny"]


def test_full_rate_series(tmp_path: Path, tiny: tuple[Scenario, Trajectory]) -> None:
    sc, tr = tiny
    path = tmp_path / "full.rrd"
    with RerunLogger(new_recording_id(), save_path=path) as log:
        log.log_trajectory(tr, sc, every=50, series_every=1, blueprint=False)
    rrd = Rrd(path)
    assert not rrd.blueprints
    assert rrd.rows("/robots/2/series/min_distance") == tr.t.size
    assert rrd.rows("/world/robots/0/heading") == 4


def test_live_calls_read_back(tmp_path: Path) -> None:
    sc = tiny_scenario()
    rid = new_recording_id()
    path = tmp_path / "live.rrd"
    log = RerunLogger(rid, save_path=path, trail_len=3, trail_piece=2)
    log.log_static_world(sc)
    ids = np.array([4, 7])
    for k in range(5):
        t = 0.1 * k
        pose = np.array([[k, 0.0, 0.0], [0.0, k, np.pi / 2]])
        log.log_robots(
            t, pose, ids, np.array([0.3, 0.3]), np.array([1.2, 1.2]),
            desired=pose + 0.5, frozen=np.array([False, k >= 3]),
        )  # fmt: skip
        log.log_leader(t, np.array([k, 1.0, 0.0]))
        log.log_scalars(t, 7, {"pose_age": 0.01 * k, "frozen": float(k >= 3)})
    log.log_event(0.25, "robot 7 froze", level="WARN", robot_id=7)
    log.log_event(0.3, "collision 4-7", level="ERROR")
    log.flush()
    log.close()
    log.close()  # idempotent
    log.log_event(1.0, "after close is a no-op")

    rrd = Rrd(path)
    assert rrd.recording_id == rid
    assert rrd.rows("/robots/7/series/pose_age") == 5
    assert rrd.column("/robots/7/series/frozen", "Scalars:scalars")[-1] == [1.0]
    np.testing.assert_allclose(rrd.times("/world/robots/4/body"), 0.1 * np.arange(5))
    # frozen robot 7 switches colour from k = 3 on; robot 4 keeps its own. A colour
    # is logged only when it changes (rerun shows the latest one)
    c7 = rrd.column("/world/robots/7/body", "Points2D:colors")
    c4 = rrd.column("/world/robots/4/body", "Points2D:colors")
    assert [None if c is None else c[0] == FROZEN_COLOR for c in c7] == [
        False, None, None, True, None
    ]  # fmt: skip
    assert [c is None for c in c4] == [False, True, True, True, True]
    # the trail: one piece per segment here (trail_piece = 2), a piece cleared once
    # the pieces after it hold trail_len points (2 kept: 1 whole, 1 growing)
    for c in range(4):
        strips = rrd.column(f"/world/robots/4/trail/{c}", "LineStrips2D:strips")
        np.testing.assert_allclose(strips[0][0], [[c, 0], [c + 1, 0]])
    cleared = rrd.column("/world/robots/4/trail/0", "Clear:is_recursive")
    assert cleared == [None, [False]]  # cleared at t = 0.3, when piece 2 began
    np.testing.assert_allclose(rrd.times("/world/robots/4/trail/0"), [0.1, 0.3])
    np.testing.assert_allclose(rrd.times("/world/robots/4/trail/1"), [0.2, 0.4])
    assert rrd.rows("/world/robots/4/trail/2") == 1  # still on screen, with piece 3
    assert rrd.rows("/world/leader/trail/3") == 1
    heading = rrd.column("/world/robots/7/heading", "Arrows2D:vectors")[-1]
    np.testing.assert_allclose(heading, [[0.0, 0.6]], atol=1e-6)  # θ = π/2, 2 r long
    assert rrd.column("/events", "TextLog:text") == [["collision 4-7"]]
    assert rrd.column("/events", "TextLog:level") == [["ERROR"]]
    assert rrd.column("/robots/7/events", "TextLog:text") == [["robot 7 froze"]]
    assert rrd.column("/robots/7/events", "TextLog:level") == [["WARN"]]
    assert rrd.rows("/events") == 1  # the call after close() logged nothing
    assert rrd.static("/__properties", "RecordingInfo:name") == ["zenform tiny"]


def test_same_recording_id_merges(tmp_path: Path) -> None:
    """Two processes' loggers with one recording id: both files carry that id."""
    rid = new_recording_id()
    a, b = tmp_path / "a.rrd", tmp_path / "b.rrd"
    for path, robot in ((a, 0), (b, 1)):
        with RerunLogger(rid, save_path=path) as log:
            for k in range(3):
                log.log_robots(0.1 * k, np.array([[robot, k, 0.0]]), [robot], 0.3, 1.2)
                log.log_scalars(0.1 * k, robot, {"v": 0.2})
    ra, rb = Rrd(a), Rrd(b)
    assert ra.recording_id == rb.recording_id == rid
    assert ra.store == rb.store  # same kind, application id and recording id
    assert "/world/robots/0/body" in ra.batches and "/world/robots/1/body" not in ra.batches

    rerun_cli = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which(
        "rerun"
    )
    if rerun_cli is None:
        return
    merged = tmp_path / "merged.rrd"
    subprocess.run(
        [rerun_cli, "rrd", "merge", str(a), str(b), "-o", str(merged)],
        check=True,
        capture_output=True,
        timeout=30,
    )
    rm = Rrd(merged)  # exactly one recording: the two streams merged into it
    assert rm.recording_id == rid
    assert rm.rows("/world/robots/0/body") == rm.rows("/world/robots/1/body") == 3
    assert rm.rows("/robots/1/series/v") == 3

    other = tmp_path / "other.rrd"  # a different id stays a separate recording
    with RerunLogger(new_recording_id(), save_path=other) as log:
        log.log_event(0.0, "elsewhere")
    both = tmp_path / "both.rrd"
    subprocess.run(
        [rerun_cli, "rrd", "merge", str(a), str(other), "-o", str(both)],
        check=True,
        capture_output=True,
        timeout=30,
    )
    assert len(rr_chunk.RrdReader(both).recordings()) == 2


def test_no_sink_is_disabled_noop(tiny: tuple[Scenario, Trajectory]) -> None:
    sc, tr = tiny
    log = RerunLogger(new_recording_id())
    assert not log.enabled and log.rec is None
    log.log_static_world(sc)
    log.log_robots(0.0, tr.pose[0], range(sc.n_robots), sc.radius, sc.range)
    log.log_leader(0.0, tr.leader[0])
    log.log_scalars(0.0, 0, {"v": 1.0})
    log.log_event(0.0, "nothing")
    log.log_trajectory(tr, sc)
    log.close()


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="not both"):
        RerunLogger("x", spawn=True, connect_url="rerun+http://127.0.0.1:1/proxy")
    with pytest.raises(ValueError, match="trail_len"):
        RerunLogger("x", trail_len=1)
    with pytest.raises(ValueError, match="trail_piece"):
        RerunLogger("x", trail_piece=1)
    with pytest.raises(ValueError, match="chunk_seconds"):
        RerunLogger("x", chunk_seconds=0.0)


def test_connect_url_tees_to_file(tmp_path: Path) -> None:
    """connect_url streams to a gRPC server (an in-process one here, no viewer) and the file."""
    import socket

    import rerun as rr

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    host = rr.RecordingStream("zenform-test-server")
    url = host.serve_grpc(grpc_port=port)
    try:
        rid = new_recording_id()
        path = tmp_path / "tee.rrd"
        with RerunLogger(rid, save_path=path, connect_url=url) as log:
            log.log_scalars(0.5, 3, {"v": 0.1})
        rrd = Rrd(path)
        assert rrd.recording_id == rid
        assert rrd.rows("/robots/3/series/v") == 1
    finally:
        host.disconnect()


def test_trail_pieces_show_last_points() -> None:
    """Replaying _Trail's pieces and clears: the visible trail holds the last
    trail_len to trail_len + 2 piece points, contiguous, ending at the newest."""
    from zenform.outputs.rerun_log import _Trail

    size, piece = 10, 4
    trail = _Trail(size, piece)
    shown: dict[int, np.ndarray] = {}
    for k in range(60):
        c, strip, clear = trail.push(np.array([k, -k]))
        if clear is not None:
            del shown[clear]
        if strip is not None:
            assert strip.shape[0] <= piece
            shown[c] = strip
        if k == 0:
            continue
        xs = np.unique(np.concatenate([s[:, 0] for s in shown.values()]))
        assert xs[-1] == k and np.all(np.diff(xs) == 1)
        assert min(size, k + 1) <= xs.size <= size + 2 * piece, (k, xs.size)


@pytest.mark.parametrize("m", [3, 4])
def test_three_or_four_obstacles_log_without_rerun_s_ambiguity_warning(
    tmp_path: Path, m: int
) -> None:
    """A list of 3 or 4 packed colours reads to rerun as one RGB(A) colour too:
    it warned in every worldsim.log of a scenario with 3 obstacles."""
    import warnings

    raw = small_raw(n=2, duration=0.2, obstacles=[[5.0 + 3 * j, 5.0] for j in range(m)])
    sc = parse_scenario(raw)
    log = RerunLogger(new_recording_id(), save_path=tmp_path / "o.rrd")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        log.log_static_world(sc)
    log.close()
    rrd = Rrd(tmp_path / "o.rrd")
    assert len(rrd.static("/world/obstacles/body", "Points2D:colors")) == m
    assert len(rrd.static("/world/obstacles/range", "Ellipses2D:colors")) == m
