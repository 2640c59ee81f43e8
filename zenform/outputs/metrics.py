"""Run metrics, computed from a recorded trajectory and its scenario alone.

Because they need nothing but what was recorded, `zenform report DIR` can
rebuild them for any run, centralized or distributed, complete or cut short.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from zenform.config.scenario import Scenario
from zenform.law.kinematics import FloatArray
from zenform.law.simulate import Trajectory

SETTLE_TOL = 0.1  # m, the "within 0.1 m of its reference"

# Samples per block of the distance scans: a block's temporaries (a megabyte or
# so for the paper's 105 pairs) are reused from block to block, where the
# whole run's would be some 150 MB of fresh memory, which a new process pays
# for page by page: 0.29 s of the paper's metrics in a fresh process, 0.10 s
# in blocks (docs/performance.md, "the metrics in blocks").
BLOCK = 1024


def position_error(tr: Trajectory, sc: Scenario) -> FloatArray:
    """(K, N) distance (m) of each robot to its *live* desired point x_l + d_i.

    A BLOCK of samples at a time, into one result (see BLOCK): the same values."""
    k = tr.pose.shape[0]
    err = np.empty(tr.pose.shape[:2])
    d = np.empty((min(k, BLOCK), tr.pose.shape[1], 2))
    for a in range(0, k, BLOCK):
        b = min(k, a + BLOCK)
        part = d[: b - a]
        np.add(tr.leader[a:b, None, :2], sc.displacements[None], out=part)
        np.subtract(part, tr.pose[a:b, :, :2], out=part)
        np.hypot(part[..., 0], part[..., 1], out=err[a:b])
    return err


def robot_distances(pose: FloatArray) -> FloatArray:
    """(K, N(N−1)/2) centre distances (m) of every robot pair, i < j.

    Computed robot-major (whole rows gathered, twice as fast as gathering
    columns) and returned as the transposed view: same values and shape.
    """
    iu, ju = np.triu_indices(pose.shape[1], 1)
    x, y = np.ascontiguousarray(pose[..., 0].T), np.ascontiguousarray(pose[..., 1].T)
    dx, dy = x[iu] - x[ju], y[iu] - y[ju]
    return _norm(dx, dy).T


def _norm(dx: FloatArray, dy: FloatArray) -> FloatArray:
    """sqrt(dx² + dy²) in place of dx (hypot's overflow care is not needed for metres)."""
    dx *= dx
    dy *= dy
    dx += dy
    return np.sqrt(dx, out=dx)


def obstacle_distances(pose: FloatArray, obstacles: FloatArray) -> FloatArray:
    """(K, N, M) centre distances (m) of every robot to every obstacle."""
    dx = pose[:, :, None, 0] - obstacles[None, None, :, 0]
    dy = pose[:, :, None, 1] - obstacles[None, None, :, 1]
    return _norm(dx, dy)


class _Entries:
    """Times a (K, P) boolean signal switches on (a signal on at k=0 counts
    once), fed a block of its rows at a time."""

    def __init__(self, p: int) -> None:
        self.count = 0
        self._prev = np.zeros(p, dtype=bool)  # the row before the first: off

    def add(self, inside: np.ndarray) -> None:
        """The next rows, at least one."""
        self.count += int(np.count_nonzero(inside[0] & ~self._prev))
        self.count += int(np.count_nonzero(inside[1:] & ~inside[:-1]))
        self._prev = inside[-1].copy()


def _distance_scan(pose: FloatArray, sc: Scenario) -> tuple[int, int, float, float]:
    """Collisions, body contacts (entries, as compute_metrics says) and the
    least robot–robot and robot–obstacle distances (inf where there is no
    such pair, NaN where a pose is) over the (K, N, 3) poses, a BLOCK of
    samples at a time: the same counts and minima as over the whole run."""
    n, m = sc.n_robots, sc.n_obstacles
    iu, ju = np.triu_indices(n, 1)
    # l < r_j for the pair seen from either robot: the larger radius decides
    rr_collide = np.maximum(sc.radius[iu], sc.radius[ju])
    rr_touch = sc.radius[iu] + sc.radius[ju]
    ro_collide = np.broadcast_to(sc.obstacle_radius[None], (n, m)).reshape(-1)
    ro_touch = (sc.obstacle_radius[None] + sc.radius[:, None]).reshape(-1)
    counts = [_Entries(iu.size), _Entries(iu.size), _Entries(n * m), _Entries(n * m)]
    least_rr: list[float] = [np.inf]
    least_ro: list[float] = [np.inf]
    for a in range(0, pose.shape[0], BLOCK):
        block = pose[a : a + BLOCK]
        if n > 1:
            dist = robot_distances(block)
            counts[0].add(dist < rr_collide)
            counts[1].add(dist < rr_touch)
            least_rr.append(dist.min())
        if m:
            lo = obstacle_distances(block, sc.obstacles).reshape(block.shape[0], -1)
            counts[2].add(lo < ro_collide)
            counts[3].add(lo < ro_touch)
            least_ro.append(lo.min())
    # np.min, not min(): a NaN distance (a run that blew up) is the minimum, as
    # it is of the whole array
    return (
        counts[0].count + counts[2].count,
        counts[1].count + counts[3].count,
        float(np.min(least_rr)),
        float(np.min(least_ro)),
    )


def _duration(t: FloatArray, dt: float, n_steps: int, log_every: int | None) -> float:
    """The simulated time a trajectory covers: through the step after its last
    sample, in whole steps (no float residue), one sample step apart when it
    was recorded every k-th step (`log_every`; None: read off its first two
    samples, 1 for one sample), and never past the run's end."""
    if not t.size:
        return 0.0
    last = round(float(t[-1]) / dt)
    stride = log_every
    if stride is None:
        stride = max(1, round(float(t[1] - t[0]) / dt)) if t.size > 1 else 1
    return min(last + stride, n_steps) * dt


def compute_metrics(tr: Trajectory, sc: Scenario, log_every: int | None = None) -> dict[str, Any]:
    """Metrics of a run (README, "The paper's Section 5").

    Distances in m, times in s, velocities in m/s, rad/s.

    collisions counts entries into a collision region l < r_j (the APF's
    singular radius) for robot–robot and robot–obstacle pairs; body_contacts
    counts entries into l < r_i + r_j (two discs of radius r touching),
    the stricter reading of the paper's "2r" line.
    """
    n = sc.n_robots
    out: dict[str, Any] = {"samples": int(tr.t.shape[0]), "robots": n, "obstacles": sc.n_obstacles}
    out["duration_s"] = _duration(tr.t, sc.dt, sc.n_steps, log_every)
    # false for a run stopped, killed or cut short (its record rebuilt by `report`)
    out["complete"] = bool(tr.t.size) and out["duration_s"] >= sc.n_steps * sc.dt
    collisions = contacts = 0
    min_rr = min_ro = float("inf")
    if tr.t.size and (n > 1 or sc.n_obstacles):
        collisions, contacts, min_rr, min_ro = _distance_scan(tr.pose, sc)
    out["collisions"] = collisions
    out["body_contacts"] = contacts
    out["min_robot_distance"] = min_rr if np.isfinite(min_rr) else None
    out["min_obstacle_distance"] = min_ro if np.isfinite(min_ro) else None

    # a NaN/inf pose (a run that blew up) is never "within tolerance": NaN > tol is False
    finite = np.isfinite(tr.pose).all(axis=(1, 2)) if tr.pose.size else np.ones(0, dtype=bool)
    out["diverged"] = bool(not finite.all())
    if out["diverged"]:
        out["diverged_time_s"] = float(tr.t[np.flatnonzero(~finite)[0]])
    err = position_error(tr, sc)
    bad = np.flatnonzero((~(err <= SETTLE_TOL)).any(axis=1)) if err.size else np.array([])
    out["settled"] = bool(bad.size == 0 or bad[-1] < tr.t.size - 1) and not out["diverged"]
    # a run that ends before its formation settles has no settle time (its last
    # sample would pass for one), and nothing "after" it
    settle = (float(tr.t[bad[-1]]) if bad.size else 0.0) if out["settled"] else None
    out["settle_time_s"] = settle
    out["final_max_position_error"] = float(err[-1].max()) if err.size else None
    frozen = np.flatnonzero(tr.frozen.any(axis=1)) if tr.frozen.size else np.array([])
    out["last_freeze_time_s"] = float(tr.t[frozen[-1]]) if frozen.size else None
    out["freeze_share"] = float(tr.frozen.mean()) if tr.frozen.size else 0.0
    if tr.v.size:
        av = np.abs(tr.v)
        out["max_abs_v"] = float(av.max())
        out["max_abs_w"] = float(np.abs(tr.w).max())
        k, i = np.unravel_index(int(np.argmax(av)), av.shape)
        out["max_abs_v_time_s"] = float(tr.t[k])
        if sc.n_obstacles:
            # where the speed peak happened: how far from the nearest obstacle
            dk = np.hypot(*(tr.pose[k, i, :2] - sc.obstacles).T)
            out["max_abs_v_obstacle_distance"] = float(dk.min())
    out["rms_error_after_settle"] = None
    if settle is not None and err.size:
        after = tr.t >= settle
        out["rms_error_after_settle"] = float(np.sqrt(np.mean(err[after] ** 2)))
    return out


PoseSeries = Sequence[tuple[FloatArray, FloatArray]]
"""Per robot: (sim times s, poses sent by then), ascending."""


# the shortest span a pose rate is given for: agents report their counts at
# 20 Hz of simulation time, so a rate over a shorter span is off by over 5 %
MIN_RATE_SPAN = 1.0  # s


def pose_rates(series: PoseSeries, settle_time: float | None, duration: float) -> dict[str, Any]:
    """Poses each robot sent per second, the mean over robots: over the run,
    before the formation settled and after (None where that span is shorter
    than MIN_RATE_SPAN). A run that never settled (settle_time None) is all
    "before".

    The counts at settle_time are read from the series' last point before it
    (agents report theirs at 20 Hz of sim time: 0.05 s resolution)."""
    if settle_time is None:
        settle_time = duration
    total = before = 0.0
    n = 0
    for t, cum in series:
        if cum.size == 0:
            continue
        n += 1
        total += float(cum[-1])
        idx = int(np.searchsorted(t, settle_time, side="left"))
        before += float(cum[idx - 1]) if idx > 0 else 0.0
    if n == 0 or duration <= 0:
        return {}
    after_span = duration - settle_time

    def rate(count: float, span: float) -> float | None:
        return count / n / span if span >= MIN_RATE_SPAN else None

    return {
        "pose_rate_hz": rate(total, duration),
        "pose_rate_hz_before_settle": rate(before, settle_time),
        "pose_rate_hz_after_settle": rate(total - before, after_span),
    }
