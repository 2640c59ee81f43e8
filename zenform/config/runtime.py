"""The `[runtime]` section: the control rate and each agent's own clock, parsed once.

[runtime]
control_rate = 50            # Hz of simulation time, every agent (default 1/dt)
[runtime.agents.4]           # one agent's own clock and rate
clock_offset = 0.5           # s; the freeze/refresh clock and φ(t) run on it
clock_drift = 1e-3
control_rate = 25            # Hz, overrides the section's for this agent
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from zenform.config.errors import ScenarioError, check_keys, fail

_AGENT_KEYS = {"clock_offset", "clock_drift", "control_rate"}
_INTEREST_KEYS = {"interest", "interest_margin", "interest_cell", "trigger"}
TRIGGERS = ("odom", "timer")


@dataclass(frozen=True)
class AgentClock:
    """An agent's own clock and rate (scenario [runtime.agents.<i>]).

    Its simulation time is t_agent = t·(1 + drift) + offset, where t is the
    run's time; Assumption 2's freeze/refresh clock and φ(t) run on it.
    control_rate (Hz of simulation time, None: the run's rate) sets how often
    it computes.
    """

    offset: float = 0.0
    drift: float = 0.0
    control_rate: float | None = None

    def time(self, t: float) -> float:
        return t * (1.0 + self.drift) + self.offset


@dataclass(frozen=True)
class RuntimeConfig:
    """The parsed [runtime] section; `clock(i)` is robot i's clock."""

    control_rate: float | None = None
    agents: Mapping[int, AgentClock] = field(default_factory=dict)
    interest: bool = True
    interest_margin: float = 2.0
    interest_cell: float | None = None
    # odom: on a loaded 2-core machine acting on the odometry's arrival (the
    # poses waiting in rings, gather 0) kept sense→act and its tail well below
    # the timer's (README, "The distributed runtime")
    trigger: str = "odom"

    def clock(self, robot: int) -> AgentClock:
        """Robot `robot`'s own clock (its control rate: config.settings.agent_control_rate)."""
        return self.agents.get(robot, AgentClock())

    def __hash__(self) -> int:
        return hash(
            (
                self.control_rate,
                tuple(sorted(self.agents.items())),
                self.interest,
                self.interest_margin,
                self.interest_cell,
                self.trigger,
            )
        )


def _number(v: Any, key: str, *, rate: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise fail(key, v, "a finite number")
    if rate and v <= 0:
        raise fail(key, v, "a rate > 0 (Hz)")
    return float(v)


def parse_runtime(raw: Any, n_robots: int) -> RuntimeConfig:
    """Validate a raw [runtime] table; every error names the full key."""
    if raw is None:
        return RuntimeConfig()
    if not isinstance(raw, Mapping):
        raise fail("runtime", raw, "a table")
    check_keys(raw, "runtime", {"control_rate", "agents", *_INTEREST_KEYS})
    rate = raw.get("control_rate")
    rate = None if rate is None else _number(rate, "runtime.control_rate", rate=True)
    per = raw.get("agents", {})
    if not isinstance(per, Mapping):
        raise fail("runtime.agents", per, "a table of robot ids")
    agents: dict[int, AgentClock] = {}
    for key, tbl in per.items():
        if not (isinstance(key, str) and key.isdigit() and int(key) < n_robots):
            raise ScenarioError(f"runtime.agents.{key}: expected a robot id in 0..{n_robots - 1}")
        where = f"runtime.agents.{key}"
        if not isinstance(tbl, Mapping):
            raise fail(where, tbl, "a table")
        check_keys(tbl, where, _AGENT_KEYS)
        drift = _number(tbl.get("clock_drift", 0.0), f"{where}.clock_drift")
        if not -0.5 < drift < 0.5:
            raise fail(f"{where}.clock_drift", drift, "|drift| < 0.5")
        own = tbl.get("control_rate")
        agents[int(key)] = AgentClock(
            offset=_number(tbl.get("clock_offset", 0.0), f"{where}.clock_offset"),
            drift=drift,
            control_rate=None if own is None else _number(own, f"{where}.control_rate", rate=True),
        )
    interest = raw.get("interest", True)
    if not isinstance(interest, bool):
        raise fail("runtime.interest", interest, "true or false")
    margin = _number(raw.get("interest_margin", 2.0), "runtime.interest_margin")
    if margin <= 0:
        raise fail("runtime.interest_margin", margin, "a margin > 0 (m)")
    cell = raw.get("interest_cell")
    if cell is not None:
        cell = _number(cell, "runtime.interest_cell")
        if cell <= 0:
            raise fail("runtime.interest_cell", cell, "a cell side > 0 (m)")
    trigger = raw.get("trigger", "odom")
    if trigger not in TRIGGERS:
        raise fail("runtime.trigger", trigger, 'one of "odom", "timer"')
    return RuntimeConfig(rate, agents, interest, margin, cell, trigger)
