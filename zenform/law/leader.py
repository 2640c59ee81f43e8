"""The virtual leader: piecewise-constant (v, ω) segments from a start pose.

The leader's pose at any time is evaluated in closed form from the start of
its current segment, so a process that only knows t (the distributed leader,
an agent after a restart) gets exactly the same numbers as the reference
simulator that steps through every t_k.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from zenform.law.kinematics import FloatArray, integrate_unicycle


@dataclass(frozen=True)
class Segment:
    """Hold (v, w) for `duration` seconds. v in m/s, w in rad/s."""

    duration: float
    v: float
    w: float


@dataclass(frozen=True)
class LeaderPlan:
    """Start pose [x, y, θ] (m, m, rad) and segments; the last one holds forever."""

    pose: tuple[float, float, float]
    segments: tuple[Segment, ...]

    def __post_init__(self) -> None:
        if not self.segments:
            raise ValueError("leader needs at least one segment, got none")

    @cached_property
    def _tables(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Segment start times (S,), start poses (S, 3), v (S,) and ω (S,): computed
        once per plan (the realtime leader evaluates the plan at every tick)."""
        times, poses = self._starts()
        vs = np.array([s.v for s in self.segments])
        ws = np.array([s.w for s in self.segments])
        return times, poses, vs, ws

    def _starts(self) -> tuple[FloatArray, FloatArray]:
        """Segment start times (S,) and start poses (S, 3)."""
        times = np.zeros(len(self.segments))
        poses = np.zeros((len(self.segments), 3))
        p = np.asarray(self.pose, dtype=np.float64)
        t = 0.0
        for k, seg in enumerate(self.segments):
            times[k], poses[k] = t, p
            p = integrate_unicycle(p, seg.v, seg.w, seg.duration)
            t += seg.duration
        return times, poses

    def states(self, t: FloatArray | float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Leader pose and velocities at times t (s, any shape, t ≥ 0).

        Returns:
            pose (..., 3), v (...), w (...). Segment k covers [T_k, T_k+1);
            beyond the last boundary the last segment continues.
        """
        t = np.asarray(t, dtype=np.float64)
        times, poses, vs, ws = self._tables
        k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1)
        pose = integrate_unicycle(poses[k], vs[k], ws[k], t - times[k])
        return pose, vs[k], ws[k]
