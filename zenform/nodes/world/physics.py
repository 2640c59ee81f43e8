"""The robots' bases: each holds its latest command and integrates it exactly.

Zero-order hold with the same closed-form integrator as the reference
simulator (zenform.law.kinematics), so a lockstep run equals it bit for bit.
No bus here: commands come in as values, poses go out as numbers.
"""

from __future__ import annotations

import math

import numpy as np

from zenform.law.kinematics import integrate_unicycle
from zenform.transport.wire import Command


class Physics:
    """The true poses of `n` robots and the commands their bases hold.

    cmd (n, 2) is (v, ω); cmd_step and cmd_wall tell which step the held
    command was computed for and the wall time it arrived (−1 and −inf before
    the first); desired and frozen are what the command reported, recorded
    alongside.
    """

    def __init__(self, poses: np.ndarray, dt: float) -> None:
        self.pose = np.array(poses, dtype=np.float64)
        self.n = len(self.pose)
        self.dt = dt
        self.cmd = np.zeros((self.n, 2))
        self.cmd_step = np.full(self.n, -1, dtype=np.int64)
        self.cmd_wall = np.full(self.n, -math.inf)
        self.desired = np.full((self.n, 3), np.nan)
        self.frozen = np.zeros(self.n, dtype=bool)
        self._frozen_odom: dict[int, np.ndarray] = {}  # lockstep pose-feed cuts

    def latch(self, msg: Command, now: float) -> bool:
        """A command reaches the base: it holds it until the next (or the
        watchdog). False, and nothing held, for one older than the held one."""
        i = msg.robot
        if msg.step < self.cmd_step[i]:
            return False
        self.cmd[i] = (msg.v, msg.w)
        self.cmd_step[i] = msg.step
        self.desired[i] = (msg.ref_x, msg.ref_y, msg.ref_theta)
        self.frozen[i] = msg.frozen
        self.cmd_wall[i] = now
        return True

    def stop(self, robots: np.ndarray) -> None:
        """Zero the held command of `robots` (a mask or indices)."""
        self.cmd[robots] = 0.0

    def integrate(self) -> None:
        """Every robot one step dt ahead with its held command."""
        self.pose = integrate_unicycle(self.pose, self.cmd[:, 0], self.cmd[:, 1], self.dt)

    def odometry(self, i: int, frozen_feed: bool = False) -> tuple[float, float, float]:
        """Robot i's measured pose; with `frozen_feed` (its feed cut in lockstep)
        the pose of the cut's start: the estimate freezes, as lockstep cannot
        skip a message."""
        if frozen_feed:
            frozen = self._frozen_odom.setdefault(i, self.pose[i].copy())
            return float(frozen[0]), float(frozen[1]), float(frozen[2])
        self._frozen_odom.pop(i, None)
        return float(self.pose[i, 0]), float(self.pose[i, 1]), float(self.pose[i, 2])
