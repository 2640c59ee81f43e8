"""How far a node's wall clock is from worldsim's: NTP-style round trips over a query.

Realtime runs put every wall time on worldsim's clock: its start message gives
the wall time of t = 0 on worldsim's host, and pose ages compare a receiver's
clock with a sender's stamp. On one host these are one clock; across hosts
they are not (docs/wire.md, "Clocks"). A node asks worldsim's `world/time`
queryable a few times; each round trip gives

    offset = t_world − (t_sent + t_received) / 2,   rtt = t_received − t_sent,

and the round trip with the smallest rtt is kept: the error of its offset is at
most rtt / 2 (Cristian's algorithm, as NTP's clock filter). An offset smaller
than that bound cannot be told from 0 and is taken as 0, so one host stays
exactly one clock.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from zenform.transport.base import Bus
from zenform.transport.wire import Clock, DropCounter, Keys, safe_decode

ROUNDS = 8
MISSES = 10  # rounds without an answer before giving up
RETRY_PAUSE = 0.05  # s between them
# A reply further than this from our own clock (s) is no worldsim's: hosts of
# one run keep their clocks within a day of each other (TLS certificates need
# it too), and a forged reply 1e9 s off once shifted every stamp of an agent.
MAX_OFFSET = 86400.0


@dataclass(frozen=True)
class ClockOffset:
    """worldsim's wall clock minus this node's (s), and the bound of its error
    (rtt/2 of the best round trip, s); rtt None: worldsim never answered."""

    offset: float = 0.0
    error: float | None = None

    @property
    def measured(self) -> bool:
        return self.error is not None

    def summary(self) -> dict[str, float | bool]:
        """For an agent's end-of-run telemetry."""
        out: dict[str, float | bool] = {"clock_measured": self.measured}
        if self.error is not None:
            out["clock_offset_ms"] = 1e3 * self.offset
            out["clock_error_ms"] = 1e3 * self.error
        return out


def best_offset(samples: list[tuple[float, float, float]]) -> ClockOffset:
    """(t_sent, t_world, t_received) round trips → the offset of the shortest."""
    if not samples:
        return ClockOffset()
    t0, tw, t1 = min(samples, key=lambda s: s[2] - s[0])
    offset, error = tw - 0.5 * (t0 + t1), 0.5 * (t1 - t0)
    return ClockOffset(0.0 if abs(offset) <= error else offset, error)


def measure(
    bus: Bus,
    keys: Keys,
    clock: Callable[[], float],
    *,
    rounds: int = ROUNDS,
    timeout: float = 1.0,
    drops: DropCounter | None = None,
    pause: Callable[[float], None] = time.sleep,
) -> ClockOffset:
    """Ask worldsim's time `rounds` times; ClockOffset() if it never answers.

    A round without an answer is skipped, after a short pause: a query that
    reaches the router before worldsim's `world/time` is declared there comes
    back empty at once. MISSES rounds in a row without any answer mean no
    worldsim (or an old one without `world/time`): the node gives up then."""
    samples = []
    misses = 0
    while len(samples) < rounds and misses < MISSES:
        t0 = clock()
        replies = bus.query(keys.time(), timeout=timeout)
        t1 = clock()
        for data in replies:
            msg = safe_decode(data, Clock, None, drops)
            if msg is None or msg.t_wall is None:
                continue
            if abs(msg.t_wall - 0.5 * (t0 + t1)) > MAX_OFFSET:
                if drops is not None:  # another reply of the round may be worldsim's
                    drops.count("clock_offset", f"a time reply {msg.t_wall - t0:.3g} s off")
                continue
            samples.append((t0, msg.t_wall, t1))
            break
        else:
            misses += 1
            pause(RETRY_PAUSE)
    return best_offset(samples)
