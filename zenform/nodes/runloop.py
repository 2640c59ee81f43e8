"""The loop every node process runs: react to messages, tick on schedule.

Until a run starts, and in lockstep, messages are handled as soon as they
arrive (the inbox wakes the loop). In realtime a node ticks at its period on a
drift-free schedule anchored at the run's wall-clock start, deadline_k =
anchor + k·period, and handles its inbox at each tick (arrival times were
stamped on receipt), so a busy stream costs no wake-ups. A tick whose work
ends after the next deadline, or that is skipped because the loop fell a
whole period behind, is a missed deadline.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from zenform.nodes.inbox import Inbox


class Served(Protocol):
    inbox: Inbox

    def poll(self, now: float) -> None: ...

    def tick(self, now: float) -> None: ...


@dataclass
class LoopStats:
    ticks: int = 0
    missed_deadlines: int = 0
    max_lateness: float = 0.0  # s a tick started after its deadline


def serve(
    node: Served,
    stop: threading.Event,
    *,
    period: Callable[[], float | None],
    anchor: Callable[[], float],
    finished: Callable[[], bool],
    clock: Callable[[], float] = time.time,
    sleep: Callable[[float], None] = time.sleep,
    idle_wait: float = 0.05,
    stats: LoopStats | None = None,
    on_stop: Callable[[float], None] | None = None,
    stop_grace: float = 20.0,
) -> LoopStats:
    """Run `node` until `finished()`, or until `stop` is set.

    period(): the tick period in wall seconds, or None for "no ticks now"
    (lockstep, or not started yet); anchor(): the wall time of tick 0.
    With `on_stop`, a set `stop` calls on_stop(now) once and the loop goes on
    (for at most `stop_grace` s) until finished() — worldsim's wind-down.
    Between realtime ticks the loop sleeps (`sleep`), it does not wait on `stop`:
    a set stop is seen at the next wake, at most a period or `idle_wait` later.
    """
    stats = stats if stats is not None else LoopStats()
    k: int | None = None
    stop_at: float | None = None
    while not finished():
        if stop.is_set():
            if on_stop is None:
                break
            if stop_at is None:
                stop_at = clock()
                on_stop(stop_at)
            elif clock() - stop_at > stop_grace:
                break
        p = period()
        if p is None:
            # a node that waits for something until a deadline says when to look again
            wake = getattr(node, "next_wake", None)
            left = wake(clock()) if wake is not None else None
            node.inbox.wait(idle_wait if left is None else min(idle_wait, left))
            node.poll(clock())
            k = None
            continue

        t0 = anchor()
        now = clock()
        if k is None:
            k = max(0, int((now - t0) / p))
        deadline = t0 + k * p
        if now < deadline:
            # Between ticks the inbox only fills; it is handled at the tick. A plain
            # sleep: Event.wait's timed lock costs about twice its CPU per wake on
            # this VM (docs/performance.md), once per tick in every node process.
            sleep(min(deadline - now, idle_wait))
            continue
        late = now - deadline
        if late > p:  # fell behind by whole periods: skip them, count them
            skipped = int(late / p)
            stats.missed_deadlines += skipped
            k += skipped
            deadline = t0 + k * p
            late = now - deadline
        stats.max_lateness = max(stats.max_lateness, late)
        node.poll(now)
        node.tick(now)
        stats.ticks += 1
        if clock() > deadline + p:
            stats.missed_deadlines += 1
        k += 1
    return stats
