"""Rerun logging: one recording shared by the launcher, the agents and worldsim.

Every process builds its own `RerunLogger` around an explicit
`rr.RecordingStream` (never the global one) with `application_id="zenform"`
and the `recording_id` the launcher handed out; the viewer (or
`rerun a.rrd b.rrd`) merges streams with equal ids into one recording.
All data lives on the `sim_time` timeline (seconds since the scenario start).

Entity layout (SI units throughout: m, s, rad, m/s, rad/s):

    world/obstacles/body       Points2D, filled discs of radius r (static)
    world/obstacles/range      Ellipses2D, outlines of radius R (static)
    world/robots/{i}/body      Points2D, filled disc r at [x, y]
    world/robots/{i}/range     Ellipses2D, outline R around [x, y]
    world/robots/{i}/heading   Arrows2D from [x, y] along θ
    world/robots/{i}/desired   Points2D, the reference point being tracked
    world/robots/{i}/trail/{c} LineStrips2D, piece c of the trail (see below)
    world/leader/...           body, heading, trail/{c} of the virtual leader
    robots/{i}/series/{name}   Scalars: TRAJECTORY_SERIES in every recording,
                               RUNTIME_SERIES in distributed runs only
    events, robots/{i}/events  TextLog (faults, collisions)

Frozen robots (the paper's reference freeze) are drawn in FROZEN_COLOR.

Size (≤ 10 kB per robot-second, tests/test_outputs.py): a trail is cut into
pieces of `trail_piece` points, each its own entity; a new point re-logs only
the growing piece (the finished ones stay on screen by rerun's latest-at
rule) and a piece is cleared once the pieces after it hold `trail_len`
points, so the viewer shows between trail_len and trail_len + 2 trail_piece
points at any time, scrubbing included. Colours are logged only when they
change (latest-at again), series are buffered and sent with `send_columns`,
and the stream is cut into chunks every `chunk_seconds` of simulation time
rather than rerun's 0.2 s of wall time (each chunk carries its own Arrow
schema: small chunks were most of the file).

Written against rerun-sdk 0.46 (`set_time(..., duration=)`, `rr.Scalars`,
`rr.TimeColumn`, `Archetype.columns`, `rr.Ellipses2D`, `rr.ChunkBatcherConfig`,
`flush(timeout_sec=0)` non-blocking); reading back is `rerun.chunk.RrdReader`.
"""

from __future__ import annotations

import math
import os
import socket
import sys
import threading
import time
import uuid
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from zenform.config.scenario import Scenario
from zenform.law.kinematics import FloatArray, wrap_angle
from zenform.law.simulate import Trajectory
from zenform.outputs.executables import rerun_executable
from zenform.outputs.palette import robot_rgb

APPLICATION_ID = "zenform"
TIMELINE = "sim_time"
DEFAULT_PORT = 9876

# Series written by log_trajectory (robots/{i}/series/{name}); live agents add
# e.g. "pose_age" through log_scalars.
TRAJECTORY_SERIES = (
    "e_x",  # m, desired x − x (global frame)
    "e_y",  # m, desired y − y
    "e_theta",  # rad, desired θ − θ wrapped to (−π, π]
    "position_error",  # m, distance to the live desired point x_l + d_i
    "v",  # m/s
    "w",  # rad/s
    "frozen",  # 0 / 1
    "min_distance",  # m, centre distance to the nearest other robot or obstacle
)
# Series only a distributed run has (worldsim logs them from the agents' telemetry).
RUNTIME_SERIES = (
    "E_x",  # m, the agent's corrected robot-frame error (eq 17)
    "E_y",  # m
    # ms, the agent's oldest neighbour pose: its wall clock minus the sender's
    # stamp, raw across hosts (clocks are not synchronised)
    "pose_age_ms",
)

# tab titles that need more than the series name
SERIES_TITLES = {"pose_age_ms": "pose_age_ms (raw: unsynchronised clocks across hosts)"}

# colours are packed 0xRRGGBBAA ints (rerun's Rgba32)
FROZEN_COLOR = 0xE61E1EFF
OBSTACLE_COLOR = 0x5A5A5AFF
OBSTACLE_RANGE_COLOR = 0x5A5A5A8C
LEADER_COLOR = 0x000000FF
LINE_WIDTH = 0.02  # m, outline / trail half-width
ARROW_WIDTH = 0.03  # m
DESIRED_RADIUS = 0.06  # m, drawn size of a desired point
LEADER_RADIUS = 0.15  # m, drawn size of the leader
LEADER_ARROW = 0.6  # m
HEADING_SCALE = 2.0  # robot arrow length in robot radii


def new_recording_id() -> str:
    """A fresh recording id (uuid4 string) for the launcher to hand to every process."""
    return str(uuid.uuid4())


def robot_color(robot_id: int, alpha: int = 255, n: int = 10) -> int:
    """Packed 0xRRGGBBAA colour of robot `robot_id` of n (the report's palette)."""
    r, g, b = robot_rgb(int(robot_id), n)
    return (r << 24) | (g << 16) | (b << 8) | alpha


def default_blueprint(
    robot_ids: Iterable[int], series: Sequence[str] = TRAJECTORY_SERIES
) -> rrb.Blueprint:
    """2D view of `world` beside one time-series tab per series name and the event log."""
    ids = [int(i) for i in robot_ids]
    plots = [
        rrb.TimeSeriesView(
            origin="/robots",
            contents=[f"/robots/{i}/series/{name}" for i in ids],
            name=SERIES_TITLES.get(name, name),
        )
        for name in series
    ]
    right: list[Any] = [rrb.TextLogView(origin="/", contents="/**", name="events")]
    if plots:
        right.insert(0, rrb.Tabs(*plots))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/world", name="world"),
            rrb.Vertical(*right, row_shares=[3, 1] if plots else None),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


def _time(t: FloatArray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn(TIMELINE, duration=np.asarray(t, dtype=np.float64))]


def min_distances(pose: FloatArray, obstacles: FloatArray, block: int = 2048) -> FloatArray:
    """(K, N) centre distance (m) of each robot to its nearest other robot or obstacle.

    pose (K, N, ≥2), obstacles (M, 2); inf when there is nothing else. Computed
    in blocks of `block` samples to bound memory for large N.
    """
    k_all, n = pose.shape[:2]
    out = np.full((k_all, n), np.inf)
    for a in range(0, k_all, block):
        p = pose[a : a + block, :, :2]
        if n > 1:
            d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
            d[:, np.arange(n), np.arange(n)] = np.inf
            out[a : a + block] = d.min(axis=2)
        if obstacles.shape[0]:
            do = np.linalg.norm(p[:, :, None] - obstacles[None, None], axis=-1)
            out[a : a + block] = np.minimum(out[a : a + block], do.min(axis=2))
    return out


def trail_pieces_kept(trail_len: int, piece: int) -> int:
    """Pieces of `piece` points on screen so that at least `trail_len` points show:
    the growing one (≥ 1 segment) and enough whole ones for the other trail_len − 2."""
    return math.ceil((trail_len - 2) / (piece - 1)) + 1


def trail_piece_of(j: int, piece: int) -> tuple[int, int]:
    """(piece index, first point) of trail point j >= 1; pieces share their end points."""
    c = (j - 1) // (piece - 1)
    return c, c * (piece - 1)


class _Trail:
    """A path's trail cut into pieces (see the module docstring).

    push(xy) returns (piece index, its points so far (P, 2) or None while the
    trail has one point, the piece to clear now or None).
    """

    def __init__(self, size: int, piece: int) -> None:
        self.piece = piece
        self.keep = trail_pieces_kept(size, piece)
        self.count = 0
        self.points: list[FloatArray] = []

    def push(self, xy: FloatArray) -> tuple[int, FloatArray | None, int | None]:
        j = self.count
        self.count += 1
        if j == 0:
            self.points = [np.array(xy, dtype=np.float64)]
            return 0, None, None
        c, start = trail_piece_of(j, self.piece)
        clear = None
        if j - 1 == start:  # a new piece begins at the last point of the one before
            self.points = self.points[-1:]
            clear = c - self.keep if c >= self.keep else None
        self.points.append(np.array(xy, dtype=np.float64))
        return c, np.array(self.points), clear


class RerunLogger:
    """Logs one process's share of the zenform recording to rerun.

    Args:
        recording_id: shared by every process of a run (see `new_recording_id`).
        save_path: write an .rrd file there (overwritten).
        spawn: start a local viewer on `port` and stream to it.
        connect_url: stream to a running viewer or gRPC server, e.g.
            "rerun+http://127.0.0.1:9876/proxy" (exclusive with `spawn`).
            rerun blocks here ~5 s if nothing listens at that url.
        trail_len: trail points kept per robot (and the leader), at least.
        trail_every: add a trail point on every `trail_every`-th
            `log_robots` / `log_leader` call per robot.
        trail_piece: points per trail piece (entity trail/{c}); a new point
            re-logs at most this many.
        chunk_seconds: cut the stream into chunks (and send the buffered
            series) every this many seconds of simulation time; default 20 s
            to a file alone, 0.25 s when a viewer watches live.
        wall_clock: also stamp rows on rerun's `log_time` timeline.

    With no sink at all the logger is disabled and every call is a no-op (a
    rerun stream without a sink would buffer in memory forever). Construction
    only creates the stream and attaches the sinks. Per-robot styling (r, R,
    labels, widths) is logged once as static data; each sample then carries
    only what moves (positions, headings, frozen colour, trail).
    """

    def __init__(
        self,
        recording_id: str,
        *,
        save_path: str | Path | None = None,
        spawn: bool = False,
        connect_url: str | None = None,
        port: int = DEFAULT_PORT,
        trail_len: int = 2000,
        trail_every: int = 1,
        trail_piece: int = 32,
        chunk_seconds: float | None = None,
        wall_clock: bool = False,
        application_id: str = APPLICATION_ID,
    ) -> None:
        if spawn and connect_url is not None:
            raise ValueError("RerunLogger: expected spawn=True or connect_url, not both")
        if trail_len < 2 or trail_every < 1 or trail_piece < 2:
            raise ValueError(
                f"RerunLogger: trail_len = {trail_len}, trail_every = {trail_every}, "
                f"trail_piece = {trail_piece}: expected trail_len >= 2, trail_every >= 1 "
                "and trail_piece >= 2"
            )
        live = spawn or connect_url is not None
        if chunk_seconds is None:
            chunk_seconds = 0.25 if live else 20.0
        if not (math.isfinite(chunk_seconds) and chunk_seconds > 0):
            raise ValueError(f"RerunLogger: chunk_seconds = {chunk_seconds}: expected > 0")
        self.recording_id = str(recording_id)
        self.live = live  # a viewer watches as the data comes (else a file only)
        self._n = 10  # robots of the run, for their colours (set by the scenario's logs)
        self.application_id = application_id
        self.save_path = Path(save_path) if save_path is not None else None
        self.trail_len = trail_len
        self.trail_every = trail_every
        self.trail_piece = trail_piece
        self.chunk_seconds = float(chunk_seconds)
        self._lock = threading.Lock()
        self._trails: dict[str, _Trail] = {}
        self._calls: dict[str, int] = {}
        self._styled: dict[str, tuple[float, ...]] = {}
        self._colors: dict[str, int] = {}  # last colour logged per entity
        self._series: dict[str, tuple[list[float], list[float]]] = {}  # path → (t, values)
        self._chunk_end = self.chunk_seconds
        self.enabled = bool(save_path is not None or spawn or connect_url)
        self.rec: rr.RecordingStream | None = None
        if not self.enabled:
            return
        # chunks are cut on simulation time (_set_time); the tick is only a backstop
        batcher = rr.ChunkBatcherConfig(flush_tick=max(60.0, 10 * self.chunk_seconds))
        rec = rr.RecordingStream(
            application_id, recording_id=self.recording_id, batcher_config=batcher
        )
        rec.set_log_time_enabled(wall_clock)
        sinks: list[Any] = []
        if self.save_path is not None:
            self.save_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(self.save_path))
        if spawn:
            connect_url, why = spawn_viewer(port)
            if connect_url is None:
                raise RuntimeError(f"RerunLogger: no viewer to show the recording: {why}")
        if connect_url is not None:
            sinks.append(rr.GrpcSink(connect_url))
        rec.set_sinks(*sinks)
        self.rec = rec

    # --- plumbing -------------------------------------------------------

    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _set_time(self, t: float) -> rr.RecordingStream | None:
        rec = self.rec
        if rec is not None:
            if t >= self._chunk_end:
                self._send_series()
                rec.flush(timeout_sec=0.0)  # starts the chunks, never waits for a sink
                with self._lock:
                    self._chunk_end = (math.floor(t / self.chunk_seconds) + 1) * self.chunk_seconds
            rec.set_time(TIMELINE, duration=float(t))
        return rec

    def _send_series(self) -> None:
        """Send the buffered series samples, one columnar chunk per series."""
        rec = self.rec
        with self._lock:
            pending, self._series = self._series, {}
        if rec is None:
            return
        for path, (ts, values) in pending.items():
            rec.send_columns(
                path,
                indexes=_time(np.asarray(ts)),
                columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)),
            )

    def send_blueprint(self, blueprint: rrb.Blueprint) -> None:
        """Send `blueprint` (e.g. `default_blueprint(...)`) as the active and default layout."""
        if self.rec is not None:
            self.rec.send_blueprint(blueprint)

    def flush(self, timeout_sec: float = 10.0) -> None:
        """Block until everything logged so far reached the sinks (at most `timeout_sec` s)."""
        if self.rec is not None:
            self.rec.flush(timeout_sec=timeout_sec)

    def close(self) -> None:
        """Flush, close the sinks (finishing the .rrd footer); later calls are no-ops.

        The sinks are closed even when the flush fails (an unreachable viewer
        raises RuntimeError here after rerun's ~5 s connect timeout).
        """
        if self.rec is not None:
            self._send_series()
        rec, self.rec = self.rec, None
        self.enabled = False
        if rec is not None:
            try:
                rec.flush(timeout_sec=30.0)
            finally:
                rec.disconnect()

    def _trail_push(self, key: str, xy: FloatArray) -> tuple[int, FloatArray | None, int | None]:
        """Feed one point into trail `key` (an entity base path): what `_Trail.push`
        says, or (0, None, None) for a point that trail_every skips."""
        with self._lock:
            k = self._calls.get(key, 0)
            self._calls[key] = k + 1
            if k % self.trail_every:
                return 0, None, None
            tr = self._trails.setdefault(key, _Trail(self.trail_len, self.trail_piece))
            return tr.push(xy)

    def _trail(self, key: str, xy: FloatArray, color: int) -> None:
        """Feed one point into trail `key` and log its piece."""
        c, strip, clear = self._trail_push(key, xy)
        rec = self.rec
        if rec is None:
            return
        if clear is not None:
            rec.log(f"{key}/trail/{clear}", rr.Clear(recursive=False))
        if strip is not None:
            rec.log(f"{key}/trail/{c}", rr.LineStrips2D([strip], colors=color, radii=LINE_WIDTH))

    def _color_changed(self, path: str, color: int) -> bool:
        """True when `path` was last logged in another colour (latest-at keeps the last one)."""
        with self._lock:
            if self._colors.get(path) == color:
                return False
            self._colors[path] = color
            return True

    def _style_robot(self, i: int, r: float, big_r: float) -> None:
        """Static per-robot components (once, again only if r or R change)."""
        rec = self.rec
        base = f"world/robots/{i}"
        with self._lock:
            if rec is None or self._styled.get(base) == (r, big_r):
                return
            self._styled[base] = (r, big_r)
        rec.log(
            f"{base}/body", rr.Points2D.from_fields(radii=[r], labels=[f"robot {i}"]), static=True
        )
        rec.log(
            f"{base}/range",
            rr.Ellipses2D.from_fields(half_sizes=[[big_r, big_r]], line_radii=[LINE_WIDTH]),
            static=True,
        )
        rec.log(
            f"{base}/heading",
            rr.Arrows2D.from_fields(colors=[LEADER_COLOR], radii=[ARROW_WIDTH]),
            static=True,
        )
        rec.log(
            f"{base}/desired",
            rr.Points2D.from_fields(radii=[DESIRED_RADIUS], colors=[robot_color(i, 200, self._n)]),
            static=True,
        )

    def _style_leader(self) -> None:
        rec = self.rec
        with self._lock:
            if rec is None or "world/leader" in self._styled:
                return
            self._styled["world/leader"] = ()
        rec.log(
            "world/leader/body",
            rr.Points2D.from_fields(
                radii=[LEADER_RADIUS], colors=[LEADER_COLOR], labels=["leader"]
            ),
            static=True,
        )
        rec.log(
            "world/leader/heading",
            rr.Arrows2D.from_fields(colors=[LEADER_COLOR], radii=[ARROW_WIDTH]),
            static=True,
        )

    # --- world ----------------------------------------------------------

    def log_static_world(self, sc: Scenario) -> None:
        """Static obstacles and the recording name.

        sc.obstacles (M, 2) centres (m) as filled discs of sc.obstacle_radius (M,)
        under world/obstacles/body and outlines of sc.obstacle_range (M,) under
        world/obstacles/range, labelled "obstacle j".
        """
        self._n = sc.n_robots
        rec = self.rec
        if rec is None:
            return
        rec.send_recording_name(f"zenform {sc.name}")
        m = sc.n_obstacles
        if m == 0:
            return
        labels = [f"obstacle {j}" for j in range(m)]
        rec.log(
            "world/obstacles/body",
            rr.Points2D(
                sc.obstacles,
                radii=sc.obstacle_radius,
                colors=np.full(m, OBSTACLE_COLOR, dtype=np.uint32),  # a list of 3 or 4 is ambiguous
                labels=labels,
                show_labels=False,
            ),
            static=True,
        )
        rec.log(
            "world/obstacles/range",
            rr.Ellipses2D(
                centers=sc.obstacles,
                half_sizes=np.repeat(sc.obstacle_range[:, None], 2, axis=1),
                colors=np.full(m, OBSTACLE_RANGE_COLOR, dtype=np.uint32),
                line_radii=[LINE_WIDTH] * m,
                labels=labels,
                show_labels=False,
            ),
            static=True,
        )

    def log_robots(
        self,
        t: float,
        pose: FloatArray,
        ids: Sequence[int] | np.ndarray,
        radius: FloatArray | float,
        range: FloatArray | float,
        desired: FloatArray | None = None,
        frozen: Sequence[bool] | np.ndarray | None = None,
    ) -> None:
        """Robot geometry at sim time `t` (s), one entity tree per robot id.

        pose (n, 3) [x, y, θ] (m, m, rad); ids (n,) robot ids; radius, range
        (n,) (or scalars) collision radius r and APF range R (m); desired
        (n, 3) reference poses or None; frozen (n,) bool or None (not frozen).
        """
        rec = self._set_time(t)
        if rec is None:
            return
        pose = np.asarray(pose, dtype=np.float64).reshape(-1, 3)
        n = pose.shape[0]
        radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,))
        range_ = np.broadcast_to(np.asarray(range, dtype=np.float64), (n,))
        for k, i in enumerate(np.asarray(ids, dtype=np.int64).reshape(n)):
            i = int(i)
            base = f"world/robots/{i}"
            self._style_robot(i, float(radius[k]), float(range_[k]))
            xy = pose[k : k + 1, :2]
            is_frozen = frozen is not None and bool(frozen[k])
            body_c = FROZEN_COLOR if is_frozen else robot_color(i, 255, self._n)
            range_c = FROZEN_COLOR if is_frozen else robot_color(i, 160, self._n)
            new_c = self._color_changed(f"{base}/body", body_c)
            rec.log(f"{base}/body", rr.Points2D(xy, colors=body_c if new_c else None))
            rec.log(f"{base}/range", rr.Ellipses2D(centers=xy, colors=range_c if new_c else None))
            length = HEADING_SCALE * radius[k]
            th = pose[k, 2]
            rec.log(
                f"{base}/heading",
                rr.Arrows2D(origins=xy, vectors=[[length * np.cos(th), length * np.sin(th)]]),
            )
            if desired is not None:
                rec.log(f"{base}/desired", rr.Points2D(np.asarray(desired)[k : k + 1, :2]))
            self._trail(base, xy[0], robot_color(i, 180, self._n))

    def log_leader(self, t: float, pose: FloatArray) -> None:
        """The virtual leader at sim time `t` (s): pose (3,) [x, y, θ] (m, m, rad)."""
        rec = self._set_time(t)
        if rec is None:
            return
        self._style_leader()
        pose = np.asarray(pose, dtype=np.float64).reshape(3)
        xy = pose[None, :2]
        rec.log("world/leader/body", rr.Points2D(xy))
        vec = [[LEADER_ARROW * np.cos(pose[2]), LEADER_ARROW * np.sin(pose[2])]]
        rec.log("world/leader/heading", rr.Arrows2D(origins=xy, vectors=vec))
        self._trail("world/leader", pose[:2], LEADER_COLOR)

    def log_scalars(self, t: float, robot_id: int, values: Mapping[str, float]) -> None:
        """One sample at sim time `t` (s) of each series robots/{robot_id}/series/{name}.

        values maps a series name to a float in SI units (m, rad, m/s, rad/s,
        s for ages, 0/1 for flags); NaN leaves a gap.
        """
        if self._set_time(t) is None:
            return
        with self._lock:
            for name, value in values.items():
                ts, vs = self._series.setdefault(f"robots/{int(robot_id)}/series/{name}", ([], []))
                ts.append(float(t))
                vs.append(float(value))

    def log_event(
        self, t: float, text: str, level: str = "INFO", robot_id: int | None = None
    ) -> None:
        """A TextLog line at sim time `t` (s) under `events` (or robots/{robot_id}/events).

        level is a rerun log level: "TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL".
        """
        rec = self._set_time(t)
        if rec is None:
            return
        path = "events" if robot_id is None else f"robots/{int(robot_id)}/events"
        rec.log(path, rr.TextLog(text, level=level))

    # --- whole runs -----------------------------------------------------

    def log_trajectory(
        self,
        tr: Trajectory,
        sc: Scenario,
        every: int = 10,
        *,
        trail_every: int | None = None,
        series_every: int | None = None,
        blueprint: bool = True,
    ) -> None:
        """Log a recorded run (K samples, N robots) with columnar sends.

        World geometry (robots, leader) at every `every`-th sample; a trail
        point every `trail_every`-th of those samples (default: one per second
        of sim time), the trail holding the last `trail_len` trail points;
        the TRAJECTORY_SERIES scalars at every `series_every`-th sample
        (default `every`; 1 logs every sample, ~6x the file size for the paper
        run; units in TRAJECTORY_SERIES). Also logs the static world and, if
        `blueprint`, sends `default_blueprint`. Entities and components are
        those of `log_robots` / `log_leader` / `log_scalars`.
        """
        self._n = sc.n_robots
        rec = self.rec
        if rec is None:
            return
        if series_every is None:
            series_every = every
        if every < 1 or series_every < 1:
            raise ValueError(f"every = {every}, series_every = {series_every}: expected >= 1")
        k_all, n = tr.pose.shape[:2]
        if trail_every is None:
            dt_geo = float(np.median(np.diff(tr.t[::every]))) if k_all > every else 1.0
            trail_every = max(1, round(1.0 / dt_geo)) if dt_geo > 0 else 1
        if trail_every < 1:
            raise ValueError(f"trail_every = {trail_every}: expected >= 1")
        self.log_static_world(sc)
        if blueprint:
            rec.send_blueprint(default_blueprint(range(n)))

        g = np.arange(0, k_all, every)
        self._send_geometry(tr.t[g], tr.pose[g], tr.desired[g], tr.frozen[g], sc.radius, sc.range)
        for i in range(n):
            xy = np.ascontiguousarray(tr.pose[g, i, :2])
            self._send_trail(
                f"world/robots/{i}", tr.t[g], xy, trail_every, robot_color(i, 180, self._n)
            )
        lxy = self._send_leader(tr.t[g], tr.leader[g])
        self._send_trail("world/leader", tr.t[g], lxy, trail_every, LEADER_COLOR)

        s = np.arange(0, k_all, series_every)
        series = trajectory_series(tr, sc, s)
        ts = _time(tr.t[s])
        for i in range(n):
            for name, values in series.items():
                rec.send_columns(
                    f"robots/{i}/series/{name}",
                    indexes=ts,
                    columns=rr.Scalars.columns(scalars=values[:, i]),
                )

    def log_frames(
        self,
        t: FloatArray,
        pose: FloatArray,
        desired: FloatArray,
        frozen: np.ndarray,
        leader: FloatArray,
        radius: FloatArray,
        reach: FloatArray,
    ) -> None:
        """S frames of robots 0..n−1 and the leader at once: what S calls of
        `log_robots` (with desired and frozen) and `log_leader` log, the same
        rows at the same times, as columns: a few rerun calls per entity
        instead of a few per entity and frame. For a recording read afterwards
        (a live viewer would see the frames a batch late).

        t (S,) sim times (s); pose, desired (S, n, 3); frozen (S, n) bool;
        leader (S, 3), its rows with a NaN not logged; radius, reach (n,) the
        collision radius r and APF range R (m).
        """
        rec = self.rec
        if rec is None or len(t) == 0:
            return
        self._send_geometry(t, pose, desired, frozen, radius, reach)
        keep = np.isfinite(leader).all(axis=1)
        if keep.any():
            self._send_leader(t[keep], leader[keep])
        for i in range(pose.shape[1]):
            self._trail_columns(
                f"world/robots/{i}", t, pose[:, i, :2], robot_color(i, 180, self._n)
            )
        self._trail_columns("world/leader", t[keep], leader[keep, :2], LEADER_COLOR)

    def _trail_columns(self, key: str, t: FloatArray, xy: FloatArray, color: int) -> None:
        """`_trail` of each point of xy (S, 2) at its time t (S,): the same
        pieces and clears, each piece's new rows sent as one column."""
        rec = self.rec
        assert rec is not None
        pieces: dict[int, tuple[list[float], list[FloatArray]]] = {}
        clears: list[tuple[float, int]] = []
        for s in range(len(t)):
            c, strip, clear = self._trail_push(key, xy[s])
            if clear is not None:
                clears.append((float(t[s]), clear))
            if strip is not None:
                times, strips = pieces.setdefault(c, ([], []))
                times.append(float(t[s]))
                strips.append(strip)
        for ts, c in clears:
            rec.set_time(TIMELINE, duration=ts)
            rec.log(f"{key}/trail/{c}", rr.Clear(recursive=False))
        for c, (times, strips) in pieces.items():
            rec.send_columns(
                f"{key}/trail/{c}",
                indexes=_time(np.asarray(times)),
                columns=rr.LineStrips2D.columns(
                    strips=strips,
                    colors=np.full(len(strips), color, dtype=np.uint32),
                    radii=np.full(len(strips), LINE_WIDTH, dtype=np.float32),
                ),
            )

    def _send_geometry(
        self,
        t: FloatArray,
        pose: FloatArray,
        desired: FloatArray,
        frozen: np.ndarray,
        radius: FloatArray,
        reach: FloatArray,
    ) -> None:
        """The robots' moving geometry of samples t (S,) as columns, entity by
        entity; colours only where they change from the last logged (latest-at
        holds them in between)."""
        rec = self.rec
        assert rec is not None
        tg = _time(t)
        for i in range(pose.shape[1]):
            base = f"world/robots/{i}"
            self._style_robot(i, float(radius[i]), float(reach[i]))
            xy = np.ascontiguousarray(pose[:, i, :2])
            rec.send_columns(f"{base}/body", indexes=tg, columns=rr.Points2D.columns(positions=xy))
            rec.send_columns(f"{base}/range", indexes=tg, columns=rr.Ellipses2D.columns(centers=xy))
            fz = np.asarray(frozen[:, i], dtype=bool)
            for part, alpha, cols in (
                ("body", 255, rr.Points2D.columns),
                ("range", 160, rr.Ellipses2D.columns),
            ):
                colour = np.where(fz, FROZEN_COLOR, robot_color(i, alpha, self._n)).astype(
                    np.uint32
                )
                with self._lock:
                    last = self._colors.get(f"{base}/{part}")
                    self._colors[f"{base}/{part}"] = int(colour[-1])
                ch = np.flatnonzero(np.r_[colour[0] != last, colour[1:] != colour[:-1]])
                if ch.size:
                    rec.send_columns(
                        f"{base}/{part}", indexes=_time(t[ch]), columns=cols(colors=colour[ch])
                    )
            length = HEADING_SCALE * radius[i]
            th = pose[:, i, 2]
            rec.send_columns(
                f"{base}/heading",
                indexes=tg,
                columns=rr.Arrows2D.columns(
                    origins=xy, vectors=np.column_stack([length * np.cos(th), length * np.sin(th)])
                ),
            )
            rec.send_columns(
                f"{base}/desired",
                indexes=tg,
                columns=rr.Points2D.columns(positions=np.ascontiguousarray(desired[:, i, :2])),
            )

    def _send_leader(self, t: FloatArray, lead: FloatArray) -> FloatArray:
        """The leader's body and heading of samples t (S,), lead (S, 3), as
        columns; returns its positions (S, 2)."""
        rec = self.rec
        assert rec is not None
        self._style_leader()
        tg = _time(t)
        lxy = np.ascontiguousarray(lead[:, :2])
        rec.send_columns(
            "world/leader/body", indexes=tg, columns=rr.Points2D.columns(positions=lxy)
        )
        vec = LEADER_ARROW * np.column_stack([np.cos(lead[:, 2]), np.sin(lead[:, 2])])
        rec.send_columns(
            "world/leader/heading",
            indexes=tg,
            columns=rr.Arrows2D.columns(origins=lxy, vectors=vec),
        )
        return lxy

    def _send_trail(
        self, base: str, tg: FloatArray, xy: FloatArray, trail_every: int, color: int
    ) -> None:
        """The trail pieces of `base` (as `_Trail` cuts them live), a point every
        `trail_every`-th geometry sample."""
        rec = self.rec
        assert rec is not None
        rows = np.arange(0, tg.size, trail_every)
        pts, tt = xy[rows], tg[rows]
        step = self.trail_piece - 1
        keep = trail_pieces_kept(self.trail_len, self.trail_piece)
        for c in range((pts.shape[0] - 2) // step + 1 if pts.shape[0] > 1 else 0):
            start = c * step
            js = np.arange(start + 1, min(start + step, pts.shape[0] - 1) + 1)
            strips = [pts[start : j + 1] for j in js]
            rec.send_columns(
                f"{base}/trail/{c}",
                indexes=_time(tt[js]),
                columns=rr.LineStrips2D.columns(
                    strips=strips,
                    colors=np.full(js.size, color, dtype=np.uint32),
                    radii=np.full(js.size, LINE_WIDTH, dtype=np.float32),
                ),
            )
            j_clear = (c + keep) * step + 1  # the first point of piece c + keep
            if j_clear < pts.shape[0]:
                rec.set_time(TIMELINE, duration=float(tt[j_clear]))
                rec.log(f"{base}/trail/{c}", rr.Clear(recursive=False))


def trajectory_series(tr: Trajectory, sc: Scenario, samples: np.ndarray) -> dict[str, FloatArray]:
    """TRAJECTORY_SERIES of the given sample indices: name → (S, N) float64."""
    return series_values(
        tr.pose[samples],
        tr.desired[samples],
        tr.v[samples],
        tr.w[samples],
        tr.frozen[samples],
        tr.leader[samples],
        sc,
    )


def series_values(
    pose: FloatArray,
    desired: FloatArray,
    v: FloatArray,
    w: FloatArray,
    frozen: np.ndarray,
    leader: FloatArray,
    sc: Scenario,
) -> dict[str, FloatArray]:
    """TRAJECTORY_SERIES of S samples: pose, desired (S, N, 3), v, w, frozen (S, N),
    leader (S, 3) → name → (S, N) float64. The live view and `log_trajectory` both
    use it, so a distributed run and `simulate --rrd` plot the same quantities."""
    e = desired - pose
    live = leader[:, None, :2] + sc.displacements[None]
    d = live - pose[..., :2]
    return {
        "e_x": e[..., 0],
        "e_y": e[..., 1],
        "e_theta": wrap_angle(e[..., 2]),
        "position_error": np.hypot(d[..., 0], d[..., 1]),
        "v": np.asarray(v, dtype=np.float64),
        "w": np.asarray(w, dtype=np.float64),
        "frozen": np.asarray(frozen, dtype=np.float64),
        "min_distance": min_distances(pose, sc.obstacles),
    }


def listening(port: int, host: str = "127.0.0.1") -> bool:
    """Does anything accept TCP connections on host:port now?"""
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


# where a Linux GUI finds its display (X11, Wayland); none set: the viewer cannot open
DISPLAY_VARIABLES = ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")


def spawn_viewer(port: int = DEFAULT_PORT, wait: float = 3.0) -> tuple[str | None, str]:
    """Start a rerun viewer (rerun's own detached process) listening on `port`.

    Returns (the URL to stream to, "") once it listens, or (None, why not). A
    viewer that cannot start (no display, no executable) never listens, and a
    live sink to it would hold each node's close for 30 s and then fail: the run
    then goes on without a live view (run.rrd is recorded either way).
    """
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if listening(port):  # one is running already: rerun's spawn would reuse it too
        return url, ""
    if sys.platform.startswith("linux") and not any(map(os.environ.get, DISPLAY_VARIABLES)):
        # the viewer would print winit's error and never listen: said at once,
        # instead of after its own and our waits
        return None, f"no display ({', '.join(DISPLAY_VARIABLES)} unset or empty)"
    exe = rerun_executable()
    if exe is None:
        return None, "no rerun executable beside Python or on PATH"
    # rerun's spawn skips a process without an enabled recording: hand it one
    rec = rr.RecordingStream(APPLICATION_ID)
    try:
        rr.spawn(port=port, connect=False, recording=rec, executable_path=exe)
    except RuntimeError as exc:
        return None, str(exc).splitlines()[0]
    deadline = time.monotonic() + wait  # rerun's spawn already waited for the port
    while not listening(port):
        if time.monotonic() > deadline:
            return None, f"no viewer listens on 127.0.0.1:{port} (no display?)"
        time.sleep(0.1)
    return url, ""


def open_logger(recording_id: str | None, save: Path | None, url: str | None) -> RerunLogger | None:
    """The logger a node process was asked for on its command line, or None."""
    if recording_id is None or (save is None and url is None):
        return None
    return RerunLogger(recording_id, save_path=save, connect_url=url)
