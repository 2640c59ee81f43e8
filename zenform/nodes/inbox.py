"""What every node's thread owns: its inbox, filled by bus callbacks, and its handles.

A node never acts inside a bus callback. Callbacks (which run on Zenoh's
threads, or inline on the in-memory bus) only append to the node's `Inbox`;
the node's own thread drains it in `poll(now)`. The node logic is therefore
single-threaded and takes wall time as an argument, so tests drive it
synchronously with a fake clock.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any

from zenform.transport.base import Bus, Subscription
from zenform.transport.wire import DropCounter

# A flood of ~14,000 puts a second from one client once kept worldsim's drain
# going for good: messages came faster than it decoded them, so its poll never
# returned, no step was taken, SIGTERM went unseen and no result was written,
# while the queue grew by 200 MB. Both are bounded now. A poll of a lockstep
# run brings about 2N + 3 messages for N robots (each pose, each command, the
# leader, the clock): LIMIT is twice that at the scenario's largest N (1000
# robots), and DRAIN_BUDGET is met from about 500 robots on, where a step then
# takes more than one poll (the trajectory is the same).
LIMIT = 4096
DRAIN_BUDGET = 1024


class Inbox:
    """Thread-safe FIFO of (kind, key, payload, arrival) filled by bus callbacks.

    The arrival wall time is stamped in the callback, so a node that handles
    its inbox only at its next tick still measures latencies to the receipt.
    At most `limit` wait: a message beyond them pushes out the oldest, counted
    in `drops` as `inbox_full`.
    """

    def __init__(
        self,
        clock: Callable[[], float] = time.time,
        *,
        limit: int = LIMIT,
        drops: DropCounter | None = None,
    ) -> None:
        self._q: deque[tuple[str, str, Any, float]] = deque(maxlen=limit)
        self._event = threading.Event()
        self.clock = clock
        self.drops = drops

    def put(self, kind: str, key: str, payload: Any) -> None:
        if self.drops is not None and len(self._q) == self._q.maxlen:
            # deque(maxlen) lets the oldest go; unlocked against the node's
            # popleft, so under a flood the count may be off by one
            self.drops.count("inbox_full")
        self._q.append((kind, key, payload, self.clock()))  # deque.append is atomic
        # set() takes a lock and notifies; once set it stays so until drain()
        # clears it BEFORE popping, so an append after the clear sets it again
        if not self._event.is_set():
            self._event.set()

    def callback(self, kind: str) -> Any:
        return lambda key, payload: self.put(kind, key, payload)

    def drain(self, budget: int = DRAIN_BUDGET) -> Iterator[tuple[str, str, Any, float]]:
        """At most `budget` messages, oldest first: a poll ends even when they come
        faster than the node takes them (what is left waits for the next poll,
        and `wait` returns at once while anything waits)."""
        self._event.clear()
        while self._q and budget > 0:
            budget -= 1
            yield self._q.popleft()

    def wait(self, timeout: float) -> None:
        """Block until something arrives or `timeout` (s) passes."""
        if not self._q:
            self._event.wait(timeout)

    def __len__(self) -> int:
        return len(self._q)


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
