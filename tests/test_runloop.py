"""The node loop's realtime schedule (zenform/nodes/runloop.py), on a fake clock.

The loop sleeps between ticks instead of waiting on the stop event; these tests
check on a clock the sleeps advance that it still ticks on its drift-free
schedule, counts a late tick, and ends at the wake after a stop.
"""

from __future__ import annotations

import threading

from zenform.nodes.inbox import Inbox
from zenform.nodes.runloop import LoopStats, serve

PERIOD = 0.01


class FakeClock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        assert s > 0.0
        self.sleeps.append(s)
        self.t += s


class Ticker:
    """A node that records its ticks; one tick may overrun (`slow_tick`), one may stop."""

    def __init__(self, clock: FakeClock, stop: threading.Event) -> None:
        self.inbox = Inbox()
        self.clock = clock
        self.stop = stop
        self.ticks: list[float] = []
        self.polls = 0
        self.slow_tick: int | None = None
        self.stop_at_tick: int | None = None

    def poll(self, now: float) -> None:
        self.polls += 1

    def tick(self, now: float) -> None:
        self.ticks.append(now)
        if len(self.ticks) == self.slow_tick:
            self.clock.t += 2.5 * PERIOD  # ends after the next deadline and past one more
        if len(self.ticks) == self.stop_at_tick:
            self.stop.set()


def _serve(node: Ticker, clock: FakeClock, stop: threading.Event, n: int) -> LoopStats:
    return serve(
        node,
        stop,
        period=lambda: PERIOD,
        anchor=lambda: 0.0,
        finished=lambda: len(node.ticks) >= n,
        clock=clock,
        sleep=clock.sleep,
    )


def test_ticks_at_the_deadlines_sleeping_in_between() -> None:
    clock, stop = FakeClock(0.0031), threading.Event()
    node = Ticker(clock, stop)
    stats = _serve(node, clock, stop, 5)
    assert stats.ticks == 5 and stats.missed_deadlines == 0
    # tick 0 is due at the start (late by less than a period: it runs now); every
    # later tick starts at its deadline, anchored at 0, not at the start
    assert [round(t / PERIOD, 9) for t in node.ticks] == [0.31, 1.0, 2.0, 3.0, 4.0]
    assert node.polls == 5  # the inbox is handled at the ticks, not between them
    assert len(clock.sleeps) == 4 and max(clock.sleeps) <= PERIOD + 1e-12


def test_an_overrun_is_a_missed_deadline_and_the_schedule_does_not_drift() -> None:
    clock, stop = FakeClock(0.0), threading.Event()
    node = Ticker(clock, stop)
    node.slow_tick = 2
    stats = _serve(node, clock, stop, 4)
    # the slow tick (at 1) ends at 3.5 periods: it is late, and deadline 2 is skipped
    assert stats.missed_deadlines == 2
    assert [round(t / PERIOD, 9) for t in node.ticks] == [0.0, 1.0, 3.5, 4.0]


def test_a_stop_during_a_sleep_ends_the_loop_at_that_wake() -> None:
    # A signal handler sets `stop` while the loop sleeps between ticks: the loop
    # must end when that sleep returns, with no tick and no further sleep.
    clock, stop = FakeClock(0.0), threading.Event()
    node = Ticker(clock, stop)
    plain = clock.sleep

    def sleep(s: float) -> None:
        plain(s)
        if len(clock.sleeps) == 3:
            stop.set()

    stats = serve(
        node,
        stop,
        period=lambda: PERIOD,
        anchor=lambda: 0.0,
        finished=lambda: len(node.ticks) >= 100,
        clock=clock,
        sleep=sleep,
    )
    assert stats.ticks == 3 and len(clock.sleeps) == 3  # ticks 0, 1, 2; then the stop
    assert round(clock.t / PERIOD, 9) == 3.0


def test_a_stop_set_by_a_tick_ends_the_loop_before_the_next_sleep() -> None:
    clock, stop = FakeClock(0.0), threading.Event()
    node = Ticker(clock, stop)
    node.stop_at_tick = 3
    stats = _serve(node, clock, stop, 100)
    assert stats.ticks == 3 and len(clock.sleeps) == 2
