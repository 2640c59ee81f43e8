"""Run settings: how a distributed run executes, the same in every process of it.

The launcher resolves them once from its flags; worldsim sends every field in
its start message (`to_params`), and the leader and agents take them from
there (`from_params`), so a setting of `zenform run` reaches every process.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from zenform.config.scenario import Scenario

MODES = ("lockstep", "realtime")
_log = logging.getLogger("zenform")
# Each setting's range (the start message carries them to every process, so
# they bound what a forged one can do: a speed of 1e308 once overflowed every
# node's first step). Speed: sim s per wall s; control rate: Hz; the rest: s.
BOUNDS: dict[str, tuple[float, float]] = {
    "speed": (1e-3, 1e3),
    "control_rate": (1e-3, 1e5),
    "watchdog": (1e-3, 1e6),
    "step_timeout": (1e-3, 1e6),
    "start_timeout": (1e-3, 1e6),
}
# How far a start's wall0 may lie from a receiver's clock (s): a run's start is
# now, or for a process joining late, this run's start (wire.md, "Clocks")
MAX_WALL0_SKEW = 1e7


@dataclass(frozen=True)
class RunSettings:
    """How a distributed run executes (identical in every process of a run).

    mode: "lockstep" (worldsim waits for every live agent each step; exact) or
    "realtime" (every process on its own fixed-rate loop; nothing waits).
    speed: simulation seconds per wall second (realtime).
    control_rate: control rate in Hz of simulation time (--control-rate); None:
    the scenario's (see run_control_rate).
    watchdog: seconds after which worldsim stops a robot whose commands
    stopped, as a robot base does: wall seconds in realtime, seconds of
    simulation time in lockstep (zenform/nodes/world/watchdog.py).
    step_timeout: wall seconds lockstep waits for a live agent before going on
    without it (its robot is stopped for that step).
    start_timeout: wall seconds worldsim waits for all agents to come alive.
    """

    mode: str = "lockstep"
    speed: float = 1.0
    control_rate: float | None = None
    watchdog: float = 0.5
    step_timeout: float = 2.0
    start_timeout: float = 60.0
    start_delay: float = 0.5
    # realtime loops share one schedule anchored at the run's wall0: worldsim
    # ticks at phase 0, the leader and the agents a fraction of a period later,
    # so each acts on inputs of the same period (a time-triggered design)
    leader_phase: float = 0.05
    agent_phase: float = 0.15
    # agents are spread over this much of the period (robot i at i/N of it), so
    # they do not all wake at one instant and queue for the cores
    agent_spread: float = 0.5
    # odometry-triggered agents wait at most this much of a period after their
    # odometry for the step's leader state and the poses of the neighbours they
    # expect (within the wait radius, docs/interest.md), so each acts on one
    # consistent instant when the machine keeps up; 0, the default: they act on
    # the odometry at once with what is in, and the poses wait in rings (no
    # wake-up per pose: README, "The distributed runtime")
    gather: float = 0.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode = {self.mode!r}: expected one of {MODES}")
        for name, (lo, hi) in BOUNDS.items():
            v = getattr(self, name)
            if name == "control_rate" and v is None:
                continue
            if isinstance(v, bool) or not (isinstance(v, int | float) and lo <= v <= hi):
                unit = " (Hz)" if name == "control_rate" else ""
                raise ValueError(f"{name} = {v!r}: expected a number in {lo:g}..{hi:g}{unit}")
        for name in ("start_delay", "leader_phase", "agent_phase", "agent_spread", "gather"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and 0 <= v < 1e6):
                raise ValueError(f"{name} = {v!r}: expected a finite number >= 0")

    def to_params(self) -> dict[str, Any]:
        """Every field, for the start message (control_rate None → 0.0: "not set")."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v if f.name == "mode" else float(v or 0.0)
        return out

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> RunSettings:
        """The settings a start message carries (see to_params); ValueError if any
        field is missing or bad, so a receiver drops the message rather than guess."""
        values: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in params:
                raise ValueError(f"start message: {f.name} is missing")
            values[f.name] = params[f.name]
        if values["control_rate"] == 0.0:
            values["control_rate"] = None
        return cls(**values)


def log_settings(who: str, settings: RunSettings) -> None:
    """One log line of the settings a node runs with (logs/<process>.log), as
    the start message and latency.json have them (control_rate 0.0: not set)."""
    _log.info("%s: run settings %s", who, json.dumps(settings.to_params(), sort_keys=True))


def parse_start(params: Mapping[str, Any], now: float | None = None) -> tuple[RunSettings, float]:
    """(settings, wall0) of a start message; ValueError if anything is off
    (given `now`, the receiver's wall clock, also a wall0 MAX_WALL0_SKEW off it)."""
    wall0 = params.get("wall0")
    if isinstance(wall0, bool) or not isinstance(wall0, int | float) or not math.isfinite(wall0):
        raise ValueError(f"start message: wall0 = {wall0!r}: expected a finite wall time")
    if now is not None and abs(wall0 - now) > MAX_WALL0_SKEW:
        raise ValueError(f"start message: wall0 = {wall0!r}: expected within {MAX_WALL0_SKEW:g} s")
    return RunSettings.from_params(params), float(wall0)


def accept_start(
    params: Mapping[str, Any],
    who: str,
    drops: Any,
    now: float | None = None,
    accepted: tuple[RunSettings, float] | None = None,
) -> tuple[RunSettings, float] | None:
    """A receiver's view of a start message: (settings, wall0), logged; or None,
    with the drop counted in `drops` (a DropCounter), for one it cannot read, and
    for one that would re-time a run already started on `accepted` (worldsim
    starts a run once: another start is not its)."""
    try:
        start = parse_start(params, now)
    except ValueError:
        drops.count("bad_start")  # never start on a start we cannot read
        return None
    if accepted is not None:
        if start != accepted:
            drops.count("bad_start")
            return None
        return start  # the same start again (a late joiner's query): said once
    log_settings(who, start[0])
    return start


def run_control_rate(sc: Scenario, settings: RunSettings) -> float:
    """The run's control rate (Hz of simulation time): --control-rate, else the
    scenario's [runtime].control_rate, else one control step per physics step."""
    return settings.control_rate or sc.runtime.control_rate or 1.0 / sc.dt


def agent_control_rate(sc: Scenario, settings: RunSettings, robot: int) -> float:
    """Robot `robot`'s control rate: its own [runtime.agents.<i>].control_rate
    (an experiment's deliberate per-robot choice), else the run's."""
    own = sc.runtime.agents.get(robot)
    if own is not None and own.control_rate is not None:
        return own.control_rate
    return run_control_rate(sc, settings)
