"""What worldsim records as events besides its own: the edges of the scripted
network faults, and which events a watcher should see as warnings.

Process faults are not here: worldsim records one only when the process
owner reports having carried it out (zenform.experiments.faults.fault_report)."""

from __future__ import annotations

import math

from zenform.config.faults import NETWORK_KINDS, Fault

WARN = frozenset(("collision", "watchdog_stop", "agent_lost", "leader_lost", "step_timeout"))


def level(kind: str) -> str:
    """The live view's level of an event of `kind`."""
    return "WARN" if kind in WARN else "INFO"


def fault_edges(faults: tuple[Fault, ...], k: int, dt: float) -> list[tuple[float, str, str]]:
    """(t, "fault" or "fault_end", description) of the scripted network faults
    that begin or end at step k (worldsim and the nodes carry those out)."""
    # compare step numbers, not float times: t + dt can round onto the next step
    edges = []
    for f in faults:
        if f.kind not in NETWORK_KINDS:
            continue
        if max(0, math.ceil(f.at / dt - 1e-9)) == k:
            edges.append((f.at, "fault", f.describe()))
        if f.duration and math.ceil((f.at + f.duration) / dt - 1e-9) == k:
            edges.append((f.at + f.duration, "fault_end", f.describe()))
    return edges
