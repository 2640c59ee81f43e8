"""Scripted faults: the `[[faults]]` entries of a scenario.

    [[faults]]
    at = 30.0              # s of simulation time
    kind = "kill_agent"    # see KINDS
    robot = 3              # the robot, for agent faults and cut_pose_feed
    duration = 5.0         # s, for stop_agent, partition and cut_pose_feed
    robots = [0, 1, 2]     # the group cut off from the rest, for partition

Process faults (kill/stop/restart an agent, kill/restart the leader) are
carried out by the launcher, which owns the processes. Network faults are
carried out by every receiver itself, on its own simulation clock, so they
are deterministic in lockstep: during a `partition` the group and the rest
do not hear each other's poses (both still hear worldsim and the leader);
during `cut_pose_feed` worldsim sends robot `robot` no odometry.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from zenform.config.errors import ScenarioError, check_keys, fail

PROCESS_KINDS = ("kill_agent", "stop_agent", "restart_agent", "kill_leader", "restart_leader")
NETWORK_KINDS = ("partition", "cut_pose_feed")
KINDS = PROCESS_KINDS + NETWORK_KINDS
_NEEDS_ROBOT = {"kill_agent", "stop_agent", "restart_agent", "cut_pose_feed"}
_NEEDS_DURATION = {"stop_agent", "partition", "cut_pose_feed"}


@dataclass(frozen=True)
class Fault:
    """One scripted fault; times in s of simulation time."""

    at: float
    kind: str
    robot: int | None = None
    duration: float = 0.0
    robots: tuple[int, ...] = ()

    def active(self, t: float) -> bool:
        """For network faults: is it in force at simulation time t?"""
        return self.at <= t < self.at + self.duration

    def describe(self) -> str:
        who = f" robot {self.robot}" if self.robot is not None else ""
        grp = f" robots {list(self.robots)}" if self.robots else ""
        dur = f" for {self.duration:g} s" if self.duration else ""
        return f"{self.kind}{who}{grp}{dur} at t={self.at:g} s"


def _robot_id(v: Any, key: str, n: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < n:
        raise fail(key, v, f"a robot id in 0..{n - 1}")
    return v


def parse_faults(raw: Any, n_robots: int) -> tuple[Fault, ...]:
    """Validate `[[faults]]` (as read from TOML); sorted by time."""
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise fail("faults", raw, "an array of tables [[faults]]")
    out = []
    for k, f in enumerate(raw):
        where = f"faults[{k}]"
        if not isinstance(f, Mapping):
            raise fail(where, f, "a table {at, kind, ...}")
        check_keys(f, where, {"at", "kind", "robot", "duration", "robots"})
        kind = f.get("kind")
        if kind not in KINDS:
            raise fail(f"{where}.kind", kind, f"one of {list(KINDS)}")
        at = f.get("at")
        if (
            isinstance(at, bool)
            or not isinstance(at, int | float)
            or not math.isfinite(at)
            or at < 0
        ):
            raise fail(f"{where}.at", at, "a time >= 0 (s of simulation time)")
        robot = None
        if kind in _NEEDS_ROBOT:
            robot = _robot_id(f.get("robot"), f"{where}.robot", n_robots)
        elif "robot" in f:
            raise ScenarioError(f"{where}.robot: {kind} takes no robot")
        duration = 0.0
        if kind in _NEEDS_DURATION:
            d = f.get("duration")
            if (
                isinstance(d, bool)
                or not isinstance(d, int | float)
                or not math.isfinite(d)
                or d <= 0
            ):
                raise fail(f"{where}.duration", d, "a duration > 0 (s)")
            duration = float(d)
        robots: tuple[int, ...] = ()
        if kind == "partition":
            group = f.get("robots")
            if not isinstance(group, list) or not group:
                raise fail(f"{where}.robots", group, "a non-empty list of robot ids")
            robots = tuple(sorted({_robot_id(r, f"{where}.robots", n_robots) for r in group}))
            if len(robots) == n_robots:
                raise fail(f"{where}.robots", group, "a group smaller than the whole formation")
        out.append(Fault(float(at), kind, robot, duration, robots))
    return tuple(sorted(out, key=lambda x: x.at))
