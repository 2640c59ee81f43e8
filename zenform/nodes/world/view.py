"""The live view (a zenform.outputs.rerun_log.RerunLogger), or none."""

from __future__ import annotations

import queue
import sys
import threading
from typing import Any, NamedTuple

import numpy as np

from zenform.config.scenario import Scenario
from zenform.nodes.world.events import level

# telemetry value → the RUNTIME_SERIES name it is logged under
_RUNTIME = {"E_x": "E_x", "E_y": "E_y", "pose_age_ms": "pose_age_ms"}


# Frames waiting for the view's thread at most (60 s of simulation at 0.1 s): a
# viewer that falls further behind loses frames, counted, rather than memory.
MAX_PENDING = 600


class _Frame(NamedTuple):
    """One frame, copied from worldsim's state for the view's thread."""

    k: int
    pose: np.ndarray
    desired: np.ndarray
    frozen: np.ndarray
    cmd: np.ndarray
    leader: np.ndarray
    tel_values: list[dict[str, Any]]


class _Event(NamedTuple):
    t: float
    text: str
    level: str


class LiveView:
    """Sends the live view the world and its blueprint once, a frame every
    `period` s of simulation time and every event; does nothing without a viewer.

    Entity paths and series are those of `RerunLogger.log_trajectory` (what
    `zenform simulate --rrd` writes), plus the RUNTIME_SERIES only a
    distributed run has.

    Every rerun call runs on a thread of the view's own: a frame of the
    paper's 15 robots takes about 11 ms of them, longer than a step, and on
    worldsim's stepping thread it made the next odometry late, so that
    odometry-triggered agents skipped a step at every frame (docs/performance.md, "This
    round: the live view off the stepping thread"). The stepping thread only
    copies a frame's arrays into the queue. Without a live viewer the frames'
    geometry goes in columns, a chunk of simulation time at a time (docs/performance.md,
    "This round: the recording in columns").
    """

    def __init__(self, viz: Any, sc: Scenario, period: float = 0.1) -> None:
        self.viz, self.sc = viz, sc
        self.every = max(1, round(period / sc.dt))
        self.dropped_frames = 0  # frames not shown: the queue was full
        self.error: str | None = None  # the first failure of the view's thread
        self._queue: queue.SimpleQueue[_Frame | _Event | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        # A live viewer gets every frame as it comes. Without one (a run.rrd only)
        # the robots' and the leader's geometry of one of the logger's chunks of
        # simulation time go as columns at once (RerunLogger.log_frames): the
        # same rows, a few rerun calls per entity instead of a few per entity and
        # frame, and chunks as large as its batcher cuts them (each carries its
        # own schema, so smaller ones would make the file larger)
        self._batch = 1
        if getattr(viz, "live", True) is False:
            self._batch = max(1, round(viz.chunk_seconds / (self.every * sc.dt)))
        self._held: list[_Frame] = []  # frames of the batch being gathered

    def start(self) -> None:
        if self.viz is None:
            return
        self._thread = threading.Thread(target=self._serve, name="live-view", daemon=True)
        self._thread.start()

    def frame(
        self,
        k: int,
        pose: np.ndarray,
        desired: np.ndarray,
        frozen: np.ndarray,
        cmd: np.ndarray,
        leader: np.ndarray,
        tel_values: list[dict[str, Any]],
    ) -> None:
        """Step k's robots, leader and each robot's scalars, if a frame is due."""
        if self._thread is None or k % self.every:
            return
        if self._queue.qsize() >= MAX_PENDING:
            self.dropped_frames += 1
            return
        # copies: worldsim's arrays are its state, which the next steps change
        copies = (np.array(a) for a in (pose, desired, frozen, cmd, leader))
        self._queue.put(_Frame(k, *copies, [dict(v) for v in tel_values]))

    def event(self, t: float, kind: str, data: dict[str, Any]) -> None:
        if self._thread is not None:
            detail = ", ".join(f"{k}={v}" for k, v in data.items())
            self._queue.put(_Event(t, f"{kind} {detail}".strip(), level(kind)))

    def close(self, timeout: float = 60.0) -> None:
        """Show what is queued (at most `timeout` s), then close the logger."""
        if self.viz is None:
            return
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(timeout)
        if self.dropped_frames:
            print(f"live view: {self.dropped_frames} frames dropped (behind)", file=sys.stderr)
        if self.error is not None:
            print(f"live view: stopped showing ({self.error})", file=sys.stderr)
        try:
            self.viz.close()
        except RuntimeError as exc:  # an unreachable viewer: the run's results come first
            print(f"live view: not closed cleanly ({exc})", file=sys.stderr)

    # --- the view's thread ------------------------------------------------------

    def _serve(self) -> None:
        try:
            self._show_world()
        except Exception as exc:  # the run goes on; close() says why the view stopped
            self.error = f"{type(exc).__name__}: {exc}"
        while (item := self._queue.get()) is not None:
            if self.error is not None:
                continue  # drained, not shown: a broken view never stops the run
            try:
                if isinstance(item, _Event):
                    self._send_held()  # the frames before it, then the event
                    self.viz.log_event(item.t, item.text, level=item.level)
                else:
                    self._show(item)
            except Exception as exc:
                self.error = f"{type(exc).__name__}: {exc}"
        if self.error is None:
            try:
                self._send_held()
            except Exception as exc:
                self.error = f"{type(exc).__name__}: {exc}"

    def _show_world(self) -> None:
        from zenform.outputs.rerun_log import (  # rerun only when there is a view
            RUNTIME_SERIES,
            TRAJECTORY_SERIES,
            default_blueprint,
        )

        self.viz.log_static_world(self.sc)
        self.viz.send_blueprint(
            default_blueprint(range(self.sc.n_robots), (*TRAJECTORY_SERIES, *RUNTIME_SERIES))
        )

    def _show(self, f: _Frame) -> None:
        from zenform.outputs.rerun_log import series_values

        k, pose, desired, frozen, cmd, leader, tel_values = f
        sc, t = self.sc, k * self.sc.dt
        n = len(pose)
        if self._batch > 1:
            self._held.append(f)
            if len(self._held) >= self._batch:
                self._send_held()
        else:
            self.viz.log_robots(
                t, pose, np.arange(n), sc.radius, sc.range, desired=desired, frozen=frozen
            )
            if np.isfinite(leader).all():
                self.viz.log_leader(t, leader)
        series = series_values(
            pose[None], desired[None], cmd[None, :, 0], cmd[None, :, 1], frozen[None],
            np.asarray(leader, dtype=np.float64)[None], sc,
        )  # fmt: skip
        for i in range(n):
            vals = tel_values[i]
            row = {name: float(v[0, i]) for name, v in series.items()}
            row.update({name: float(vals[q]) for q, name in _RUNTIME.items() if q in vals})
            self.viz.log_scalars(t, i, row)

    def _send_held(self) -> None:
        """The geometry of the frames gathered so far, as columns."""
        held, self._held = self._held, []
        if not held:
            return
        self.viz.log_frames(
            np.array([f.k for f in held]) * self.sc.dt,
            np.stack([f.pose for f in held]),
            np.stack([f.desired for f in held]),
            np.stack([f.frozen for f in held]),
            np.stack([f.leader for f in held]),
            self.sc.radius,
            self.sc.range,
        )
