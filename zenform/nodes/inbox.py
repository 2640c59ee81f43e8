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
