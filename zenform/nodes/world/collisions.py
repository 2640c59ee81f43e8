"""Collision detection: bodies closer than their collision radius.

The collision region is l < r_j, and for two robots the larger radius
decides, as in zenform.outputs.metrics; a contact is one collision from the
step it begins until the bodies part, not one per step.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class Contact(NamedTuple):
    robot: int
    other: str  # "robot j" or "obstacle m"
    distance: float  # m, centre to centre


class Collisions:
    """Contacts of n robots (radius (n,)) with each other and with fixed
    obstacles (positions (m, 2), radius (m,))."""

    def __init__(self, radius: np.ndarray, obstacles: np.ndarray, obstacle_radius: np.ndarray):
        radius = np.asarray(radius, dtype=np.float64)
        self.n = n = len(radius)
        self.obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
        body = np.concatenate([radius, np.asarray(obstacle_radius, dtype=np.float64)])
        thr = np.broadcast_to(body[None, :], (n, len(body))).copy()
        thr[:, :n] = np.maximum(radius[:, None], radius[None, :])
        self.radius = thr
        self.inside = np.zeros(thr.shape, dtype=bool)
        self.count = 0
        self.min_distance = math.inf

    def check(self, pose: np.ndarray) -> list[Contact]:
        """The contacts that begin at `pose` (n, ≥2); counts them."""
        p = pose[:, :2]
        bodies = np.concatenate([p, self.obstacles])
        d = np.hypot(*(p[:, None, :] - bodies[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(d[:, : self.n], np.inf)
        inside = d < self.radius
        new = inside & ~self.inside
        found = []
        if new.any():
            for i, j in zip(*np.nonzero(new), strict=True):
                if j < self.n and j < i:
                    continue  # a robot pair is one collision, seen from the lower id
                other = f"robot {j}" if j < self.n else f"obstacle {j - self.n}"
                found.append(Contact(int(i), other, float(d[i, j])))
        self.count += len(found)
        self.inside = inside
        if self.n > 1 or len(self.obstacles):
            self.min_distance = min(self.min_distance, float(d.min()))
        return found
