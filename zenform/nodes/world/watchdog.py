"""The bases' command watchdog: a robot whose commands stop coming stops.

One watchdog for both run modes; only its clock differs. In lockstep it
counts steps: a held command computed `timeout` seconds of simulation time
ago or earlier is stale. In realtime it counts wall seconds since the held
command arrived: older than `timeout` is stale.
"""

from __future__ import annotations

import math

import numpy as np


class Watchdog:
    """Stale-command detection for `n` robots; `stops` counts the stops."""

    def __init__(self, n: int, timeout: float, dt: float, lockstep: bool) -> None:
        self.timeout = timeout
        self.lockstep = lockstep
        self.steps = max(1, math.ceil(timeout / dt - 1e-9))
        self.stopped = np.zeros(n, dtype=bool)
        self.stops = 0

    def stale(
        self, step: int, now: float, cmd_step: np.ndarray, cmd_wall: np.ndarray
    ) -> np.ndarray:
        """(n,) bool: whose held command is too old at step `step`, wall time `now`."""
        if self.lockstep:
            return step - cmd_step >= self.steps
        return now - cmd_wall > self.timeout

    def check(
        self, step: int, now: float, cmd_step: np.ndarray, cmd_wall: np.ndarray
    ) -> tuple[np.ndarray, list[int]]:
        """(stale mask, robots newly stopped). A robot never commanded
        (cmd_step −1) is stale but not counted: it had nothing to stop."""
        stale = self.stale(step, now, cmd_step, cmd_wall)
        newly = stale & ~self.stopped & (cmd_step >= 0)
        self.stopped = stale
        stopped = [int(i) for i in np.flatnonzero(newly)]
        self.stops += len(stopped)
        return stale, stopped
