"""The live figures worldsim publishes on world/status for a watcher.

A few numbers, a few times a second: where the run is, how close bodies
came, how far the formation is from the leader's live target.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


class Status:
    """When the next status is due: at most one every `period` wall s."""

    def __init__(self, period: float = 0.2) -> None:
        self.period = period
        self.last = -math.inf

    def due(self, now: float) -> bool:
        """True (and the clock restarts) once `period` s have passed since the last."""
        if now - self.last > self.period:
            self.last = now
            return True
        return False


def figures(
    *,
    step: int,
    n_steps: int,
    dt: float,
    collisions: int,
    min_distance: float,
    leader: np.ndarray,
    displacements: np.ndarray,
    pose: np.ndarray,
    alive: int,
) -> dict[str, Any]:
    """The status message's params; −1 stands for a figure not known yet."""
    # each robot's target is the leader's live position plus its displacement
    err = np.hypot(*(leader[:2] + displacements - pose[:, :2]).T)
    return {
        "step": step,
        "steps": n_steps,
        "t": step * dt,
        "collisions": collisions,
        "min_distance": min_distance if math.isfinite(min_distance) else -1.0,
        "max_error": float(np.nanmax(err)) if np.isfinite(err).any() else -1.0,
        "alive": alive,
    }
