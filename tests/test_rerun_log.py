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
        table = pa.Table.from_batches(self.batches[path]).sort_by(TIMELINE)
        return table.column(name).to_pylist()

    def static(self, path: str, name: str) -> Any:
        """The latest static value of a component (None if never logged)."""
        vals = [b.column(name)[0].as_py() for b in self.statics[path] if name in b.schema.names]
        return vals[-1] if vals else None

    def times(self, path: str) -> np.ndarray:
        """sim_time of an entity's rows, seconds, sorted."""
        table = pa.Table.from_batches(self.batches[path])
        ns = table.column(TIMELINE).cast(pa.int64()).to_numpy()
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
        for part in ("body", "range", "heading", "desired", "trail"):
            assert rrd.rows(f"/world/robots/{i}/{part}") > 0, (i, part)
        assert rrd.rows(f"/world/robots/{i}/body") == g.size
        pos = np.array(rrd.column(f"/world/robots/{i}/body", "Points2D:positions"))
        np.testing.assert_allclose(pos[:, 0], tr.pose[g, i, :2], atol=1e-5)
        np.testing.assert_allclose(rrd.times(f"/world/robots/{i}/body"), tr.t[g], atol=1e-9)
        for name in TRAJECTORY_SERIES:
            entity = f"/robots/{i}/series/{name}"
            assert rrd.rows(entity) == g.size, entity
        v = np.array(rrd.column(f"/robots/{i}/series/v", "Scalars:scalars"))[:, 0]
        np.testing.assert_allclose(v, tr.v[g, i])
    assert rrd.rows("/world/leader/body") == g.size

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
    assert rrd.rows("/world/robots/2/body") == 4


def test_live_calls_read_back(tmp_path: Path) -> None:
    sc = tiny_scenario()
    rid = new_recording_id()
    path = tmp_path / "live.rrd"
    log = RerunLogger(rid, save_path=path, trail_len=3)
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
    # frozen robot 7 switches colour from k = 3 on; robot 4 keeps its own
    frozen_rgba = FROZEN_COLOR
    c7 = [row[0] for row in rrd.column("/world/robots/7/body", "Points2D:colors")]
    c4 = [row[0] for row in rrd.column("/world/robots/4/body", "Points2D:colors")]
    assert [c == frozen_rgba for c in c7] == [False, False, False, True, True]
    assert frozen_rgba not in c4
    # the trail is bounded to trail_len points and starts once it has two
    trail = rrd.column("/world/robots/4/trail", "LineStrips2D:strips")
    assert [len(s[0]) for s in trail] == [2, 3, 3, 3]
    np.testing.assert_allclose(trail[-1][0], [[2, 0], [3, 0], [4, 0]])
    assert rrd.rows("/world/leader/trail") == 4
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


def test_trail_ring_buffer_keeps_last_points() -> None:
    from zenform.outputs.rerun_log import _Trail

    trail = _Trail(4)
    for k in range(23):  # wraps the 8-slot buffer several times
        strip = trail.push(np.array([k, -k]))
        want = np.arange(max(0, k - 3), k + 1)
        np.testing.assert_array_equal(strip, np.column_stack([want, -want]))
