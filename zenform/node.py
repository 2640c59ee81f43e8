"""What every node (agent, worldsim, leader) shares: settings, inbox, histograms.

A node never acts inside a bus callback. Callbacks (which run on Zenoh's
threads, or inline on the in-memory bus) only append to the node's `Inbox`;
the node's own thread drains it in `poll(now)`. The node logic is therefore
single-threaded and takes wall time as an argument, so tests drive it
synchronously with a fake clock.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from zenform.bus import Bus, Subscription

MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class RunSettings:
    """How a distributed run executes (identical in every process of a run).

    mode: "lockstep" (worldsim waits for every live agent each step; exact) or
    "realtime" (every process on its own fixed-rate loop; nothing waits).
    speed: simulation seconds per wall second (realtime).
    control_rate: agent control rate in Hz of simulation time; None → 1/dt.
    watchdog: wall seconds after which worldsim stops a robot whose commands
    stopped (realtime), as a robot base does.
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

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode = {self.mode!r}: expected one of {MODES}")
        for name in ("speed", "watchdog", "step_timeout", "start_timeout"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} = {v!r}: expected a finite number > 0")
        if self.control_rate is not None and not (
            math.isfinite(self.control_rate) and self.control_rate > 0
        ):
            raise ValueError(f"control_rate = {self.control_rate!r}: expected a number > 0 (Hz)")

    def with_params(self, params: dict[str, Any]) -> RunSettings:
        """These settings updated from a start message's params (see to_params)."""
        mode = params.get("mode", self.mode)
        rate = params.get("control_rate", self.control_rate or 0.0)
        return replace(
            self,
            mode=mode if mode in MODES else self.mode,
            speed=float(params.get("speed", self.speed)),
            control_rate=float(rate) if rate else self.control_rate,
            watchdog=float(params.get("watchdog", self.watchdog)),
        )

    def to_params(self) -> dict[str, Any]:
        """As a flat dict for the start message (None → 0: "one per step")."""
        return {
            "mode": self.mode,
            "speed": float(self.speed),
            "control_rate": float(self.control_rate or 0.0),
            "watchdog": float(self.watchdog),
        }


class Inbox:
    """Thread-safe FIFO of (kind, key, payload, arrival) filled by bus callbacks.

    The arrival wall time is stamped in the callback, so a node that handles
    its inbox only at its next tick still measures latencies to the receipt.
    """

    def __init__(self, clock: Callable[[], float] = time.time) -> None:
        self._q: deque[tuple[str, str, Any, float]] = deque()
        self._event = threading.Event()
        self.clock = clock

    def put(self, kind: str, key: str, payload: Any) -> None:
        self._q.append((kind, key, payload, self.clock()))  # deque.append is atomic
        # set() takes a lock and notifies; once set it stays so until drain()
        # clears it BEFORE popping, so an append after the clear sets it again
        if not self._event.is_set():
            self._event.set()

    def callback(self, kind: str) -> Any:
        return lambda key, payload: self.put(kind, key, payload)

    def drain(self) -> Iterator[tuple[str, str, Any, float]]:
        self._event.clear()
        while self._q:
            yield self._q.popleft()

    def wait(self, timeout: float) -> None:
        """Block until something arrives or `timeout` (s) passes."""
        if not self._q:
            self._event.wait(timeout)

    def __len__(self) -> int:
        return len(self._q)


class Histogram:
    """Log-spaced histogram of durations (s), 1 % resolution, 1 µs–1000 s.

    Constant memory whatever the run length; percentiles are read off the
    bin edges (within 1 %). Negative values count as 0, non-finite ones are
    ignored. `add` only appends to a buffer (it runs for every neighbour at
    every control tick); the buffer is binned with numpy every FLUSH values
    and before any read.
    """

    LO, HI, RATIO = 1e-6, 1e3, 1.01
    FLUSH = 4096

    def __init__(self) -> None:
        self.n_bins = math.ceil(math.log(self.HI / self.LO) / math.log(self.RATIO)) + 2
        self.counts = np.zeros(self.n_bins, dtype=np.int64)
        self._count = 0
        self._max = 0.0
        self._buf: list[float] = []

    def add(self, x: float) -> None:
        self._buf.append(x)
        if len(self._buf) >= self.FLUSH:
            self._flush()

    def _flush(self) -> None:
        if not self._buf:
            return
        x = np.asarray(self._buf, dtype=np.float64)
        self._buf = []
        x = np.maximum(x[np.isfinite(x)], 0.0)
        if not x.size:
            return
        self._count += int(x.size)
        self._max = max(self._max, float(x.max()))
        b = np.zeros(x.size, dtype=np.int64)
        up = x > self.LO
        b[up] = 1 + (np.log(x[up] / self.LO) / math.log(self.RATIO)).astype(np.int64)
        np.add.at(self.counts, np.minimum(b, self.n_bins - 1), 1)

    @property
    def count(self) -> int:
        self._flush()
        return self._count

    @property
    def max(self) -> float:
        self._flush()
        return self._max

    def quantile(self, q: float) -> float | None:
        if self.count == 0:
            return None
        b = int(np.searchsorted(np.cumsum(self.counts), q * self.count, side="left"))
        if b == 0:
            return min(self.max, self.LO)
        return min(self.max, self.LO * self.RATIO**b)

    def summary(self, scale: float = 1e3) -> dict[str, float | int | None]:
        """p50/p99/max (default in ms) and the sample count."""
        q = [self.quantile(p) for p in (0.5, 0.99)]
        return {
            "p50": None if q[0] is None else q[0] * scale,
            "p99": None if q[1] is None else q[1] * scale,
            "max": self.max * scale if self.count else None,
            "count": self.count,
        }


class Subscriptions:
    """The bus handles a node owns, closed together."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self._subs: list[Subscription] = []

    def add(self, sub: Subscription) -> Subscription:
        self._subs.append(sub)
        return sub

    def close(self) -> None:
        while self._subs:
            with contextlib.suppress(Exception):
                self._subs.pop().close()


class NetFilter:
    """The scenario's network impairment, applied by one receiver to what it decodes.

    `admit` hands back the items usable right away and parks the others;
    `due` releases the parked ones whose time has come. In realtime the
    delays are wall seconds from arrival; in lockstep a message of step s with
    a delay of d steps becomes usable at step s + d, which keeps lockstep runs
    deterministic (see zenform.impair for the model and its seeding).
    """

    def __init__(self, sc: Any, receiver: int | str, mode: str) -> None:
        from zenform.impair import DelayQueue, Impairment, network_of

        self.imp = Impairment(network_of(sc), sc.seed, receiver)
        self.perfect = self.imp.is_perfect
        self.mode = mode
        self.dt = sc.dt
        self.queue: Any = DelayQueue()
        self.lost = 0
        self.copies = 0

    def admit(
        self, kind: str, sender: int | None, item: Any, step: int, arrival: float
    ) -> list[Any]:
        if self.perfect:
            return [item]
        if self.mode == "lockstep":
            delays: list[Any] = self.imp.deliveries_steps(kind, sender, self.dt)
            at: float = step
        else:
            delays = self.imp.deliveries(kind, sender)
            at = arrival
        if not delays:
            self.lost += 1
            return []
        self.copies += len(delays)
        self.queue.push(item, at, delays)
        return self.queue.pop_due(at)  # a zero delay is usable at once

    def due(self, now: float, step: int) -> list[Any]:
        if self.perfect or not len(self.queue):
            return []
        return self.queue.pop_due(step if self.mode == "lockstep" else now)


@dataclass(frozen=True)
class AgentClock:
    """An agent's own clock and rate (scenario [runtime.agents.<i>]).

    Its simulation time is t_agent = t·(1 + drift) + offset, where t is the
    run's time; Assumption 2's freeze/refresh clock and φ(t) run on it.
    control_rate (Hz of simulation time, None: 1/dt) sets how often it computes.
    """

    offset: float = 0.0
    drift: float = 0.0
    control_rate: float | None = None

    def time(self, t: float) -> float:
        return t * (1.0 + self.drift) + self.offset


def agent_clock(sc: Any, robot: int) -> AgentClock:
    """Robot `robot`'s clock settings from the scenario's [runtime] section."""
    return parse_agent_clock(sc.extra.get("runtime", {}), robot)


def parse_agent_clock(rt: Any, robot: int) -> AgentClock:
    """Robot `robot`'s clock settings from a raw [runtime] table (validated)."""
    from zenform.scenario import ScenarioError, check_keys

    if not isinstance(rt, dict):
        raise ScenarioError(f"runtime = {rt!r}: expected a table")
    check_keys(rt, "runtime", {"control_rate", "agents"})
    per = rt.get("agents", {})
    if not isinstance(per, dict):
        raise ScenarioError(f"runtime.agents = {per!r}: expected a table of robot ids")
    mine = per.get(str(robot), {})
    values: dict[str, float | None] = {"control_rate": rt.get("control_rate")}
    for key in ("clock_offset", "clock_drift", "control_rate"):
        if key in mine:
            values[key] = mine[key]
    check_keys(mine, f"runtime.agents.{robot}", {"clock_offset", "clock_drift", "control_rate"})
    for key, v in values.items():
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ScenarioError(f"runtime.agents.{robot}.{key} = {v!r}: expected a finite number")
        if key == "control_rate" and v <= 0:
            raise ScenarioError(f"runtime ... control_rate = {v!r}: expected a rate > 0 (Hz)")
        if key == "clock_drift" and not -0.5 < v < 0.5:
            raise ScenarioError(
                f"runtime.agents.{robot}.clock_drift = {v!r}: expected |drift| < 0.5"
            )
    rate = values.get("control_rate")
    return AgentClock(
        offset=float(values.get("clock_offset") or 0.0),
        drift=float(values.get("clock_drift") or 0.0),
        control_rate=float(rate) if rate is not None else None,
    )
