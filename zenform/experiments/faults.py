"""Carrying out the scripted faults of a scenario (parsed in zenform.config.faults).

Network faults are carried out by every receiver itself, on its own
simulation clock, so they are deterministic in lockstep; worldsim records
their edges itself (zenform.nodes.world.events.fault_edges).

Process faults are carried out by whoever owns the processes: the launcher
(launch/main.py) or the in-memory runner (zenform.nodes.inproc). worldsim
cannot know that a process was killed or stopped, so it records a process
fault only when its executor reports it on the control key with
`fault_report`. In lockstep worldsim holds a fault's step until that report
comes (or a step timeout passes), so a fault acts at its step whatever the
executor's view of the run's time lags by; a worldsim no launcher started
refuses a scenario with process faults unless told another program carries
them out (worldsim's --external-faults; under docker compose nobody does).
"""

from __future__ import annotations

import math
from typing import Any

from zenform.config.faults import PROCESS_KINDS, Fault
from zenform.transport.wire import Control

REPORT = "fault"  # the Control command: a process fault was carried out
EDGES = ("begin", "end")  # "end": a stopped process resumed
SKIPPED = "skipped"  # a report's param: the executor had nothing to carry it out on


def partitioned(faults: tuple[Fault, ...], t: float, a: int, b: int) -> bool:
    """True if robots a and b are on two sides of a partition in force at t."""
    for f in faults:
        if f.kind == "partition" and f.active(t) and ((a in f.robots) != (b in f.robots)):
            return True
    return False


def pose_feed_cut(faults: tuple[Fault, ...], t: float, robot: int) -> bool:
    return any(f.kind == "cut_pose_feed" and f.robot == robot and f.active(t) for f in faults)


def step_of(t: float, dt: float) -> int:
    """The first step at or after simulation time t (compares steps, not floats)."""
    return max(0, math.ceil(t / dt - 1e-9))


def process_schedule(
    faults: tuple[Fault, ...], dt: float, n_steps: int
) -> list[tuple[int, int, Fault, str]]:
    """(step, index in `faults`, fault, "begin" or "end") of every process fault
    edge of a run of n_steps, in the order to carry them out; "end" is a stopped
    agent's resumption. A fault that begins at or after the last step never
    happens (Scenario's late_faults warns of it); a stop that would end after
    it ends with the run, so the agent resumes and sends its summary."""
    out = []
    for n, f in enumerate(faults):
        begin = step_of(f.at, dt)
        if f.kind not in PROCESS_KINDS or begin >= n_steps:
            continue
        out.append((begin, n, f, "begin"))
        if f.kind == "stop_agent":
            out.append((min(step_of(f.at + f.duration, dt), n_steps), n, f, "end"))
    return sorted(out, key=lambda e: (e[0], e[1], e[3] == "end"))


def process_edges(
    faults: tuple[Fault, ...], k: int, dt: float, n_steps: int
) -> list[tuple[int, Fault, str]]:
    """(index in `faults`, fault, edge) of the process fault edges to carry out
    at step k (process_schedule)."""
    return [(n, f, e) for step, n, f, e in process_schedule(faults, dt, n_steps) if step == k]


def fault_report(index: int, edge: str, skipped: bool = False) -> Control:
    """The message an executor publishes on Keys.control() once it HAS carried
    out process fault `index` of the scenario's faults (edge "begin"/"end"), or
    (skipped) once it reached it and had nothing to carry it out on: a process
    already gone, or one it does not own. A lockstep worldsim holds the fault's
    step until the report comes (docs/wire.md, "Control")."""
    if edge not in EDGES:
        raise ValueError(f"fault edge {edge!r}: expected one of {list(EDGES)}")
    params: dict[str, Any] = {"index": index, "edge": edge}
    if skipped:
        params[SKIPPED] = True
    return Control(command=REPORT, params=params)


def read_fault_report(
    params: dict[str, Any], faults: tuple[Fault, ...]
) -> tuple[int, Fault, str, bool]:
    """(index, fault, edge, skipped) of a report; ValueError for one naming no
    process fault of this scenario (a receiver drops and counts it)."""
    index, edge, skipped = params.get("index"), params.get("edge"), params.get(SKIPPED, False)
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(faults):
        raise ValueError(f"fault report: index {index!r} is not a fault of the scenario")
    f = faults[index]
    if f.kind not in PROCESS_KINDS:
        raise ValueError(f"fault report: {f.kind} is a network fault, recorded by worldsim")
    if edge not in EDGES or (edge == "end" and f.kind != "stop_agent"):
        raise ValueError(f"fault report: edge {edge!r} of {f.kind}")
    if not isinstance(skipped, bool):
        raise ValueError(f"fault report: {SKIPPED} {skipped!r} is not true or false")
    return index, f, edge, skipped


def robots_mask(robots: set[int] | list[int]) -> str:
    """Robot ids as a hex bit mask: the start message's "alive" (Control params
    are scalars of at most 256 characters; 1000 robots make 250 hex digits)."""
    return format(sum(1 << j for j in set(robots)), "x")


def robots_of_mask(mask: object) -> frozenset[int] | None:
    """The ids of a robots_mask; None for anything that is not one."""
    if not isinstance(mask, str) or not mask or len(mask) > 256:
        return None
    try:
        bits = int(mask, 16)
    except ValueError:
        return None
    return frozenset(j for j in range(bits.bit_length()) if bits >> j & 1)
