"""The robots' bases: each holds its latest command and integrates it exactly.

Zero-order hold with the same closed-form integrator as the reference
simulator (zenform.law.kinematics), so a lockstep run equals it bit for bit.
No bus here: commands come in as values, poses go out as numbers.
In realtime a command takes over at the simulation time it arrived: a step
during which a new command arrived is integrated in two exact pieces, the
held command up to the arrival and the new one after it, as a base applies a
command from the moment it gets it (no look-ahead, no extra step of delay).
"""

from __future__ import annotations

import math

import numpy as np

from zenform.law.kinematics import V_BOUND, W_BOUND, BaseBounds, integrate_unicycle
from zenform.transport.wire import Command


class Physics:
    """The true poses of `n` robots and the commands their bases hold.

    cmd (n, 2) is (v, ω); cmd_step and cmd_wall tell which step the held
    command was computed for and the wall time it arrived (−1 and −inf before
    the first); desired and frozen are what the command reported, recorded
    alongside.
    """

    def __init__(
        self, poses: np.ndarray, dt: float, v_max: float = V_BOUND, w_max: float = W_BOUND
    ) -> None:
        self.pose = np.array(poses, dtype=np.float64)
        # the bounds every latched command is clamped to (the scenario's, else the physical)
        self.bounds = BaseBounds(v_max, w_max)
        # realtime: a command that arrived at simulation time next_at (s) takes
        # over from the held one then (inf: none waiting)
        self.next_cmd = np.zeros((len(self.pose), 2))
        self.next_at = np.full(len(self.pose), math.inf)
        self.clamped = 0  # commands clamped
        self.last_clamped = False  # whether the last latched command was
        self.n = len(self.pose)
        self.dt = dt
        self.cmd = np.zeros((self.n, 2))
        self.cmd_step = np.full(self.n, -1, dtype=np.int64)
        self.cmd_wall = np.full(self.n, -math.inf)
        self.desired = np.full((self.n, 3), np.nan)
        self.frozen = np.zeros(self.n, dtype=bool)
        self._frozen_odom: dict[int, np.ndarray] = {}  # lockstep pose-feed cuts

    def latch(self, msg: Command, now: float, at: float | None = None) -> bool:
        """A command reaches the base: it holds it until the next (or the
        watchdog). False, and nothing held, for one older than the held one.

        at: realtime, the simulation time (s) it arrived: it takes over then,
        within the step `integrate(t)` covers (None: at once, as lockstep)."""
        i = msg.robot
        if msg.step < self.cmd_step[i]:
            return False
        v, w = self.bounds.clamp(msg.v, msg.w)
        self.last_clamped = v != msg.v or w != msg.w
        self.clamped += self.last_clamped
        if at is None:
            self.cmd[i] = (v, w)
            self.next_at[i] = math.inf
        else:
            self.next_cmd[i] = (v, w)
            self.next_at[i] = at
        self.cmd_step[i] = msg.step
        self.desired[i] = (msg.ref_x, msg.ref_y, msg.ref_theta)
        self.frozen[i] = msg.frozen
        self.cmd_wall[i] = now
        return True

    def stop(self, robots: np.ndarray) -> None:
        """Zero the held command of `robots` (a mask or indices), and any waiting one."""
        self.cmd[robots] = 0.0
        self.next_at[robots] = math.inf

    def step_cmd(self, t: float | None = None) -> np.ndarray:
        """(n, 2) the command of the step starting at t: the one that takes over
        within it where one arrived (realtime), else the held one."""
        if t is None:
            return self.cmd
        return np.where((self.next_at < t + self.dt)[:, None], self.next_cmd, self.cmd)

    def take_over(self, t: float) -> None:
        """Commands that arrived by simulation time t become the held ones."""
        due = self.next_at <= t
        if due.any():
            self.cmd[due] = self.next_cmd[due]
            self.next_at[due] = math.inf

    def integrate(self, t: float | None = None) -> None:
        """Every robot one step dt ahead with its held command.

        t: realtime, the simulation time the step starts at: a command that
        arrived within [t, t + dt) takes over at its arrival."""
        if t is None:
            self.pose = integrate_unicycle(self.pose, self.cmd[:, 0], self.cmd[:, 1], self.dt)
            return
        self.take_over(t)
        split = self.next_at < t + self.dt
        if not split.any():
            self.pose = integrate_unicycle(self.pose, self.cmd[:, 0], self.cmd[:, 1], self.dt)
            return
        first = np.where(split, self.next_at - t, self.dt)
        self.pose = integrate_unicycle(self.pose, self.cmd[:, 0], self.cmd[:, 1], first)
        self.take_over(t + self.dt)  # the split ones: the new command for the rest
        rest = self.dt - first[split]
        self.pose[split] = integrate_unicycle(
            self.pose[split], self.cmd[split, 0], self.cmd[split, 1], rest
        )

    def odometry(self, i: int, frozen_feed: bool = False) -> tuple[float, float, float]:
        """Robot i's measured pose; with `frozen_feed` (its feed cut in lockstep)
        the pose of the cut's start: the estimate freezes, as lockstep cannot
        skip a message."""
        if frozen_feed:
            frozen = self._frozen_odom.setdefault(i, self.pose[i].copy())
            return float(frozen[0]), float(frozen[1]), float(frozen[2])
        self._frozen_odom.pop(i, None)
        return float(self.pose[i, 0]), float(self.pose[i, 1]), float(self.pose[i, 2])
