"""Carrying out the scripted faults of a scenario (parsed in zenform.config.faults).

Network faults are carried out by every receiver itself, on its own
simulation clock, so they are deterministic in lockstep.
"""

from __future__ import annotations

from zenform.config.faults import Fault


def partitioned(faults: tuple[Fault, ...], t: float, a: int, b: int) -> bool:
    """True if robots a and b are on two sides of a partition in force at t."""
    for f in faults:
        if f.kind == "partition" and f.active(t) and ((a in f.robots) != (b in f.robots)):
            return True
    return False


def pose_feed_cut(faults: tuple[Fault, ...], t: float, robot: int) -> bool:
    return any(f.kind == "cut_pose_feed" and f.robot == robot and f.active(t) for f in faults)
