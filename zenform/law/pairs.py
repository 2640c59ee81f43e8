"""Which (robot, body) pairs the APF has to look at.

For a handful of robots every pair is cheap (`DensePairs`). For many robots a
Verlet neighbour list (`VerletPairs`) keeps every pair closer than R + skin,
built with a KD-tree and rebuilt only once some robot has moved more than
skin/2 since the last build — so no pair can cross into range unseen. A pair
out of range contributes an exact 0.0 to the sums in `control.repulsion`,
and both lists are sorted alike, so both finders give the same numbers.

Bodies are indexed robots first (0..N−1), then obstacles (N..N+M−1).
scipy (a third of a second to import) is imported by `VerletPairs` only:
the dense finder of a small run needs none of it.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from zenform.law.control import PairSet
from zenform.law.kinematics import FloatArray


class PairFinder(Protocol):
    def pairs(self, pos: FloatArray) -> PairSet:
        """Pairs valid for robot positions pos (N, 2) in m."""
        ...


class DensePairs:
    """Every robot feels every other robot and every obstacle."""

    def __init__(self, n: int, body_r: FloatArray, body_R: FloatArray) -> None:
        m = body_r.shape[0]
        pi, pj = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
        keep = pi != pj
        self._set = PairSet.build(pi[keep], pj[keep], body_r, body_R)

    def pairs(self, pos: FloatArray) -> PairSet:
        return self._set


class VerletPairs:
    """Neighbour list with a skin; exact for any motion (see module doc).

    Args:
        n: number of robots; obstacles: (M, 2) static centres (m);
        body_r, body_R: (N+M,) radii and ranges; skin: extra margin (m).
    """

    def __init__(
        self,
        n: int,
        obstacles: FloatArray,
        body_r: FloatArray,
        body_R: FloatArray,
        skin: float = 0.5,
    ) -> None:
        self.n = n
        self.body_r, self.body_R = body_r, body_R
        self.cut = float(np.max(body_R)) + skin
        self.half_skin = 0.5 * skin
        self.obstacles = obstacles
        from scipy.spatial import cKDTree

        self.obs_tree = cKDTree(obstacles) if obstacles.shape[0] else None
        self._anchor: FloatArray | None = None
        self._set: PairSet | None = None
        self.rebuilds = 0

    def _build(self, pos: FloatArray) -> PairSet:
        from scipy.spatial import cKDTree

        self.rebuilds += 1
        rr = cKDTree(pos).query_pairs(self.cut, output_type="ndarray")
        pi = [rr[:, 0], rr[:, 1]]
        pj = [rr[:, 1], rr[:, 0]]
        if self.obs_tree is not None:
            hits = cKDTree(pos).sparse_distance_matrix(
                self.obs_tree, self.cut, output_type="ndarray"
            )
            pi.append(hits["i"].astype(np.intp))
            pj.append(hits["j"].astype(np.intp) + self.n)
        return PairSet.build(
            np.concatenate(pi).astype(np.intp),
            np.concatenate(pj).astype(np.intp),
            self.body_r,
            self.body_R,
        )

    def pairs(self, pos: FloatArray) -> PairSet:
        if self._anchor is not None and self._set is not None:
            moved = pos - self._anchor
            if float(np.max(moved[:, 0] ** 2 + moved[:, 1] ** 2)) <= self.half_skin**2:
                return self._set
        self._anchor = pos.copy()
        self._set = self._build(pos)
        return self._set


def make_pair_finder(
    kind: str, n: int, obstacles: FloatArray, body_r: FloatArray, body_R: FloatArray
) -> PairFinder:
    """kind: "dense", "verlet" or "auto" (dense up to 64 robots)."""
    if kind == "auto":
        kind = "dense" if n <= 64 else "verlet"
    if kind == "dense":
        return DensePairs(n, body_r, body_R)
    if kind == "verlet":
        return VerletPairs(n, obstacles, body_r, body_R)
    raise ValueError(f"pair finder {kind!r}: expected 'auto', 'dense' or 'verlet'")
