"""Spatial interest: an agent hears only the robots that can come within its APF range.

V and its gradient are exactly zero beyond R (docs/paper-notes.md, "APF"), so a
robot farther than R from robot i changes nothing in robot i's control. Each
agent publishes its pose under the grid cell it stands in,
``<ns>/cell/<cx>/<cy>/robot/<i>/pose``, and subscribes to every cell that
meets the disk of radius `reach` = R + margin around itself, re-declaring as
it moves. docs/interest.md derives the numbers; in short, with d the most two
robots can close in on each other between two of their poses:

* hearing: a robot is heard from the moment it is within reach − d, so with
  margin ≥ 2d it is heard well before it can be within R;
* lockstep waits, at step k, for exactly the robots it heard at step k − 1
  within `wait` = R + margin / 2 (the rest cannot reach R by step k, and their
  step-k pose may not even be routed to it): the set is decided from what was
  heard, so it is the same in every run of a seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from zenform.config.scenario import Scenario

Cell = tuple[int, int]


@dataclass(frozen=True)
class InterestGrid:
    """Cells of side `cell` (m); an agent hears the cells within `reach` (m) of it."""

    cell: float
    reach: float
    wait: float
    range: float  # R, the largest APF range among the robots
    # the longest an impaired network holds a neighbour's pose, s (its margin
    # share is in reach and wait already): how old a pose heard in time can be
    hold: float = 0.0

    def cell_of(self, x: float, y: float) -> Cell:
        return math.floor(x / self.cell), math.floor(y / self.cell)

    def cells_around(self, x: float, y: float, extra: float = 0.0) -> frozenset[Cell]:
        """Every cell whose square comes within `reach` + extra of (x, y)."""
        c, r = self.cell, self.reach + extra
        cx0, cy0 = math.floor((x - r) / c), math.floor((y - r) / c)
        cx1, cy1 = math.floor((x + r) / c), math.floor((y + r) / c)
        out = set()
        for cx in range(cx0, cx1 + 1):
            dx = max(cx * c - x, 0.0, x - (cx + 1) * c)
            for cy in range(cy0, cy1 + 1):
                dy = max(cy * c - y, 0.0, y - (cy + 1) * c)
                if dx * dx + dy * dy <= r * r:
                    out.add((cx, cy))
        return frozenset(out)


def interest_of(sc: Scenario) -> InterestGrid | None:
    """The scenario's interest grid, or None: every agent hears every robot.

    None when [runtime].interest is off, with send-on-delta ([agent]
    publish_delta) and with predict = "law". Under [network] impairment (docs/interest.md, "Under
    impairment"): lost, duplicated, delayed commands and leader states change
    nothing here; neighbour poses held up to H s widen the margin by 2·v_max·H,
    so it needs the bases' bound `control.v_max` and a bounded H (no normal,
    exponential or pareto jitter); an impaired own pose (odometry) turns it off,
    as the own position it follows may then jump by any amount."""
    rt = sc.runtime
    # send-on-delta: a robot in a cell newly subscribed to may not speak for a
    # heartbeat, so it would go unheard (docs/reckoning.md)
    if not rt.interest or sc.agent.on_delta or sc.agent.law:
        return None  # predict = "law" runs every robot's law: it hears every robot
    net, hold, extra = sc.network, 0.0, 0.0
    if not net.is_perfect:
        if not all(p.is_perfect for p in net.streams("own_pose")):
            return None
        hold = net.max_hold("neighbour_pose")
        if hold > 0.0:
            v_max = sc.control.v_max
            if not (math.isfinite(hold) and math.isfinite(v_max)):
                return None  # a delayed pose is then judged by where its robot was, unbounded
            extra = 2.0 * v_max * hold
    big_r = float(sc.range.max())
    margin = rt.interest_margin + extra
    reach = big_r + margin
    cell = rt.interest_cell if rt.interest_cell is not None else reach / 2.0
    return InterestGrid(cell=cell, reach=reach, wait=big_r + margin / 2.0, range=big_r, hold=hold)
