"""The in-memory `Bus`: synchronous, callbacks invoked inline in publish order.

Several nodes share one `InMemoryHub`; each gets its own `InMemoryBus` handle
(``hub.client()`` or ``bus.client()``) whose close() removes only its own
subscriptions, queryables, watchers and liveliness tokens (watchers elsewhere
then see alive=False), like closing one Zenoh session.
"""

from __future__ import annotations

import itertools
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from zenform.transport.base import (
    BusClosedError,
    LivelinessCallback,
    QueryHandler,
    SampleCallback,
    Subscription,
    check_deferred,
    check_key,
    chunks,
    keyexpr_intersects,
)


@dataclass(eq=False)
class _Entry:
    owner: InMemoryBus
    expr: str
    fn: Callable
    seq: int
    closed: bool = False
    ring: deque[tuple[str, bytes]] | None = None  # a deferred subscription's samples


class _Handle:
    """A Subscription whose close() runs once."""

    __slots__ = ("_close", "_done")

    def __init__(self, close: Callable[[], None]):
        self._close = close
        self._done = False

    def close(self) -> None:
        if not self._done:
            self._done = True
            self._close()


class InMemoryHub:
    """The shared 'network' of InMemoryBus handles.

    strict=True (default) re-raises an exception from a user callback at the
    publish/query/... call that triggered it (tests see bugs); strict=False
    counts it in `callback_errors` and carries on, as ZenohBus does.
    """

    def __init__(self, *, strict: bool = True):
        self.strict = strict
        self.callback_errors = 0
        self.last_error: BaseException | None = None
        self._lock = threading.RLock()
        self._seq = itertools.count()
        self._subs: list[_Entry] = []
        self._queryables: list[_Entry] = []
        self._watchers: list[_Entry] = []
        # key -> list of token entries alive on that key (reference-counted:
        # alive=True on the first, alive=False when the last is dropped)
        self._tokens: dict[str, list[_Entry]] = {}
        # concrete key -> the subscriptions it reaches; matching every
        # expression on every publish dominated in-memory runs. Cleared whenever
        # a subscription comes or goes.
        self._routes: dict[str, list[_Entry]] = {}
        self.ring_overflow = 0  # samples a full deferred ring dropped (its oldest), all handles
        self.published = 0  # messages published through any handle: a run's progress

    def client(self) -> InMemoryBus:
        """A new bus handle on this hub (like a new Zenoh session)."""
        return InMemoryBus(self)

    def alive_keys(self) -> list[str]:
        """Keys with at least one live token, in first-declaration order."""
        with self._lock:
            return list(self._tokens)

    def _call(self, fn: Callable, *args: object) -> object:
        try:
            return fn(*args)
        except Exception as e:
            with self._lock:
                self.callback_errors += 1
                self.last_error = e
            if self.strict:
                raise
            return None

    def _notify(self, key: str, alive: bool) -> None:
        with self._lock:
            targets = list(self._watchers)
        for w in targets:
            if not w.closed and keyexpr_intersects(w.expr, key):
                self._call(w.fn, key, alive)


class InMemoryBus:
    """A synchronous, deterministic Bus; handles share an InMemoryHub.

    ``InMemoryBus()`` makes a fresh hub; ``bus.client()`` a sibling handle.
    Like Zenoh, a handle receives its own publications.
    """

    def __init__(self, hub: InMemoryHub | None = None):
        self.hub = hub if hub is not None else InMemoryHub()
        self._closed = False
        self._mine: list[_Entry] = []
        self._my_tokens: list[_Entry] = []
        self._rings: list[_Entry] = []  # this handle's deferred subscriptions, for pump()
        self.ring_overflow = 0  # samples this handle's full deferred rings dropped

    @classmethod
    def create_hub(cls, *, strict: bool = True) -> InMemoryHub:
        return InMemoryHub(strict=strict)

    def client(self) -> InMemoryBus:
        """Another handle on the same hub."""
        return InMemoryBus(self.hub)

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def callback_errors(self) -> int:
        return self.hub.callback_errors

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosedError("bus handle is closed")

    def _add(self, registry: list[_Entry], expr: str, fn: Callable) -> _Entry:
        e = _Entry(self, expr, fn, next(self.hub._seq))
        with self.hub._lock:
            registry.append(e)
            self._mine.append(e)
            self.hub._routes.clear()
        return e

    def _remove(self, registry: list[_Entry], e: _Entry) -> None:
        with self.hub._lock:
            e.closed = True
            self.hub._routes.clear()
            if e in registry:
                registry.remove(e)

            if e in self._mine:
                self._mine.remove(e)
            if e in self._rings:
                self._rings.remove(e)

    # -- pub/sub
    def publish(self, key: str, payload: bytes) -> None:
        self._check_open()
        data = bytes(payload)
        hub = self.hub
        hub.published += 1
        with hub._lock:
            targets = hub._routes.get(key)
            if targets is None:  # a key routed before was checked then
                check_key(key)
                targets = [s for s in hub._subs if keyexpr_intersects(s.expr, key)]

                hub._routes[key] = targets
        for s in targets:
            if s.closed:
                continue
            if s.ring is not None:
                if len(s.ring) == s.ring.maxlen:  # a full ring drops its oldest: counted
                    with hub._lock:
                        s.owner.ring_overflow += 1
                        hub.ring_overflow += 1
                s.ring.append((key, data))
            else:
                hub._call(s.fn, key, data)

    def subscribe(
        self, key_expr: str, callback: SampleCallback, *, deferred: int = 0
    ) -> Subscription:
        self._check_open()
        chunks(key_expr, "key_expr")
        deferred = check_deferred(deferred)
        e = self._add(self.hub._subs, key_expr, callback)
        if deferred:
            e.ring = deque(maxlen=deferred)
            with self.hub._lock:
                self._rings.append(e)
        return _Handle(lambda: self._remove(self.hub._subs, e))

    def pump(self) -> int:
        n = 0
        # a copy made without releasing the GIL: a callback may close a ring
        for e in tuple(self._rings):
            ring = e.ring
            while ring and not e.closed:
                key, data = ring.popleft()
                self.hub._call(e.fn, key, data)
                n += 1
        return n

    # -- query/reply
    def queryable(self, key: str, handler: QueryHandler) -> Subscription:
        self._check_open()
        chunks(key, "key")
        e = self._add(self.hub._queryables, key, handler)
        return _Handle(lambda: self._remove(self.hub._queryables, e))

    def query(self, key: str, payload: bytes = b"", timeout: float = 1.0) -> list[bytes]:
        """Replies of every intersecting queryable, in declaration order (no waiting)."""
        self._check_open()
        chunks(key, "key")
        data = bytes(payload)
        with self.hub._lock:
            targets = list(self.hub._queryables)
        replies: list[bytes] = []
        for q in targets:
            if q.closed or not keyexpr_intersects(q.expr, key):
                continue
            r = self.hub._call(q.fn, key, data)
            if r is not None:
                replies.append(bytes(r))
        return replies

    # -- liveliness
    def liveliness_token(self, key: str) -> Subscription:
        self._check_open()
        check_key(key)
        e = _Entry(self, key, lambda: None, next(self.hub._seq))
        with self.hub._lock:
            holders = self.hub._tokens.setdefault(key, [])
            holders.append(e)
            first = len(holders) == 1
            self._my_tokens.append(e)
        if first:
            self.hub._notify(key, True)
        return _Handle(lambda: self._drop_token(e))

    def _drop_token(self, e: _Entry) -> None:
        with self.hub._lock:
            if e.closed:
                return
            e.closed = True
            if e in self._my_tokens:
                self._my_tokens.remove(e)
            holders = self.hub._tokens.get(e.expr, [])
            if e in holders:
                holders.remove(e)
            last = not holders
            if last:
                self.hub._tokens.pop(e.expr, None)
        if last:
            self.hub._notify(e.expr, False)

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        """Reports tokens already alive (alive=True) inline, then every change."""
        self._check_open()
        chunks(key_expr, "key_expr")
        e = self._add(self.hub._watchers, key_expr, callback)
        for key in self.hub.alive_keys():
            if not e.closed and keyexpr_intersects(key_expr, key):
                self.hub._call(callback, key, True)
        return _Handle(lambda: self._remove(self.hub._watchers, e))

    def close(self) -> None:
        """Undeclare this handle's entities; its tokens die (others see alive=False)."""
        if self._closed:
            return
        self._closed = True
        with self.hub._lock:
            mine = list(self._mine)
        for e in mine:
            for reg in (self.hub._subs, self.hub._queryables, self.hub._watchers):
                if e in reg:
                    self._remove(reg, e)
        for t in list(self._my_tokens):
            self._drop_token(t)

    def __enter__(self) -> InMemoryBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
