"""The I/O seam: the `Bus` protocol the nodes talk to, and Zenoh's key-expression rules.

Nodes (agents, worldsim, the leader) only talk to a `Bus`. Its implementations
are zenform.transport.zenoh_bus.ZenohBus (the network) and
zenform.transport.memory.InMemoryBus (tests and the deterministic simulator).

Key expressions follow Zenoh: chunks separated by ``/``; ``*`` matches exactly
one chunk, ``**`` zero or more chunks.  The sub-chunk wildcards ``$*`` and the
characters ``?`` ``#`` are not supported (ValueError).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Protocol, runtime_checkable

SampleCallback = Callable[[str, bytes], None]
QueryHandler = Callable[[str, bytes], bytes | None]
LivelinessCallback = Callable[[str, bool], None]


@runtime_checkable
class Subscription(Protocol):
    """Something declared on a bus; close() undeclares it (idempotent)."""

    def close(self) -> None: ...


@runtime_checkable
class Bus(Protocol):
    """Publish/subscribe, query/reply and liveliness, as the nodes use them."""

    def publish(self, key: str, payload: bytes) -> None:
        """Send payload on a concrete key (best effort)."""
        ...

    def subscribe(
        self, key_expr: str, callback: SampleCallback, *, deferred: int = 0
    ) -> Subscription:
        """callback(key, payload) for every sample on a key matching key_expr.

        deferred = n > 0: samples wait in a ring of the latest n (older ones
        are dropped) until `pump()` hands them to callback in the caller's
        thread; a node that reads its inputs at its own ticks is then not
        woken once per sample.
        """
        ...

    def pump(self) -> int:
        """Hand every deferred subscription's waiting samples to its callback,
        here and now; the number of samples handed."""
        ...

    def queryable(self, key: str, handler: QueryHandler) -> Subscription:
        """Answer queries on key: handler(query_key, request) -> reply or None."""
        ...

    def query(self, key: str, payload: bytes = b"", timeout: float = 1.0) -> list[bytes]:
        """Ask every matching queryable; the replies received within timeout (s)."""
        ...

    def liveliness_token(self, key: str) -> Subscription:
        """Declare key alive until the token (or the bus) is closed."""
        ...

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        """callback(key, alive): first for tokens already alive, then on changes."""
        ...

    def close(self) -> None:
        """Undeclare everything of this handle (idempotent)."""
        ...


# --------------------------------------------------------------- key expressions


def chunks(expr: str, what: str) -> tuple[str, ...]:
    if not isinstance(expr, str) or not expr:
        raise ValueError(f"{what} = {expr!r}: expected a non-empty key expression")
    parts = tuple(expr.split("/"))
    for c in parts:
        if not c:
            raise ValueError(f"{what} = {expr!r}: empty chunk (leading, trailing or double '/')")
        if c in ("*", "**"):
            continue
        if any(ch in c for ch in "*$?#"):
            raise ValueError(
                f"{what} = {expr!r}: chunk {c!r}; only whole-chunk '*' and '**' wildcards "
                "are supported, and '?', '#' are not allowed"
            )
    return parts


def check_deferred(n: object) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"deferred = {n!r}: expected a ring size >= 0 (0: not deferred)")
    return n


def is_concrete(key: str) -> bool:
    """True if key is a valid key expression without wildcards."""
    return not any(c in ("*", "**") for c in chunks(key, "key"))


def check_key(key: str) -> str:
    """key itself if it is a valid concrete key, else ValueError."""
    if not is_concrete(key):
        raise ValueError(f"key = {key!r}: expected a concrete key (no wildcards)")
    return key


@functools.lru_cache(maxsize=65536)
def keyexpr_intersects(a: str, b: str) -> bool:
    """True if some concrete key matches both key expressions a and b."""
    ca, cb = chunks(a, "key expression"), chunks(b, "key expression")

    @functools.cache
    def inter(i: int, j: int) -> bool:
        a_end, b_end = i == len(ca), j == len(cb)
        if a_end and b_end:
            return True
        # a ** matches no more chunk, or swallows the other side's next chunk
        if not a_end and ca[i] == "**":
            return inter(i + 1, j) or (not b_end and inter(i, j + 1))
        if not b_end and cb[j] == "**":
            return inter(i, j + 1) or (not a_end and inter(i + 1, j))
        if a_end or b_end:
            return False
        if ca[i] == "*" or cb[j] == "*" or ca[i] == cb[j]:
            return inter(i + 1, j + 1)
        return False

    return inter(0, 0)


def keyexpr_matches(expr: str, key: str) -> bool:
    """True if the concrete key matches the key expression expr (Zenoh's * and **)."""
    check_key(key)
    return keyexpr_intersects(expr, key)


# ------------------------------------------------------------------- in memory


class BusClosedError(RuntimeError):
    """An operation on a closed bus handle."""
