"""zenform.transport.memory: key-expression matching and InMemoryBus semantics."""

from __future__ import annotations

import itertools
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zenform.transport.base import (
    Bus,
    BusClosedError,
    Subscription,
    is_concrete,
    keyexpr_intersects,
    keyexpr_matches,
)
from zenform.transport.memory import InMemoryBus, InMemoryHub
from zenform.transport.wire import Keys

K = Keys("zenform/t")

# ------------------------------------------------------------ key expressions


@pytest.mark.parametrize(
    ("expr", "key", "want"),
    [
        ("a/b", "a/b", True),
        ("a/b", "a/c", False),
        ("a/b", "a/b/c", False),
        ("a/*", "a/b", True),
        ("a/*", "a", False),
        ("a/*", "a/b/c", False),
        ("*/b", "a/b", True),
        ("a/*/c", "a/x/c", True),
        ("a/*/c", "a/c", False),
        ("a/**", "a", True),  # ** is zero or more chunks
        ("a/**", "a/b", True),
        ("a/**", "a/b/c/d", True),
        ("a/**", "b/a", False),
        ("**", "a/b/c", True),
        ("**/c", "c", True),
        ("**/c", "a/b/c", True),
        ("**/c", "a/b/c/d", False),
        ("a/**/c", "a/c", True),
        ("a/**/c", "a/b/b/c", True),
        ("a/**/c", "a/b/d", False),
        ("a/**/b/*", "a/x/b/y", True),
        ("a/**/b/*", "a/b", False),
        ("zenform/t/robot/*/pose", K.pose(3), True),
        ("zenform/t/robot/*/pose", K.cmd(3), False),
        ("zenform/t/**", K.pose(3), True),
        ("zenform/u/**", K.pose(3), False),
        ("zenform/t/robot/*/pose", "zenform/t2/robot/3/pose", False),
    ],
)
def test_keyexpr_matches(expr: str, key: str, want: bool) -> None:
    assert keyexpr_matches(expr, key) is want


@pytest.mark.parametrize("bad", ["", "/a", "a/", "a//b", "a*", "a/b*c", "a/$*", "a/?", "a#"])
def test_keyexpr_invalid(bad: str) -> None:
    with pytest.raises(ValueError):
        keyexpr_matches(bad, "a")
    with pytest.raises(ValueError):
        keyexpr_matches("a/**", bad)


def test_matches_requires_concrete_key() -> None:
    with pytest.raises(ValueError, match="concrete"):
        keyexpr_matches("a/*", "a/*")
    assert is_concrete("a/b") and not is_concrete("a/*") and not is_concrete("**")


def _regex(expr: str) -> re.Pattern[str]:
    """Reference semantics: keys are '/'-joined chunks of [ab]; chunk-level globs."""
    out = []
    for c in expr.split("/"):
        out.append({"*": r"/[ab]", "**": r"(?:/[ab])*"}.get(c, "/" + re.escape(c)))
    return re.compile("".join(out))


# a shortest common key has at most (non-** chunks of a) + (of b) <= 6 chunks
CONCRETE = ["/".join(p) for n in range(1, 7) for p in itertools.product("ab", repeat=n)]
chunk = st.sampled_from(["a", "b", "*", "**"])
exprs = st.lists(chunk, min_size=1, max_size=4).map("/".join)


@settings(max_examples=300, deadline=None, database=None)
@given(a=exprs, b=exprs)
def test_intersection_against_brute_force(a: str, b: str) -> None:
    ra, rb = _regex(a), _regex(b)
    # a concrete key has >= 1 chunk; two all-'**' expressions share 1-chunk keys too
    witnesses = [k for k in CONCRETE if ra.fullmatch("/" + k) and rb.fullmatch("/" + k)]
    assert keyexpr_intersects(a, b) == bool(witnesses), (a, b, witnesses)
    assert keyexpr_intersects(a, b) == keyexpr_intersects(b, a)
    for k in CONCRETE:
        assert keyexpr_matches(a, k) == bool(ra.fullmatch("/" + k)), (a, k)


# -------------------------------------------------------------------- pub/sub


def test_protocol_conformance() -> None:
    bus = InMemoryBus()
    assert isinstance(bus, Bus)
    assert isinstance(bus.subscribe("a", lambda k, p: None), Subscription)


def test_publish_delivers_inline_in_order() -> None:
    hub = InMemoryHub()
    a, b = hub.client(), hub.client()
    got: list[tuple[str, str, bytes]] = []
    b.subscribe(K.all_poses(), lambda k, p: got.append(("poses", k, p)))
    a.subscribe(K.everything(), lambda k, p: got.append(("all", k, p)))
    a.publish(K.pose(1), b"p1")
    a.publish(K.cmd(1), b"c1")
    b.publish(K.pose(2), bytearray(b"p2"))
    assert got == [
        ("poses", K.pose(1), b"p1"),
        ("all", K.pose(1), b"p1"),  # a handle also gets its own publications
        ("all", K.cmd(1), b"c1"),
        ("poses", K.pose(2), b"p2"),
        ("all", K.pose(2), b"p2"),
    ]
    assert all(type(p) is bytes for _, _, p in got)


def test_deferred_subscription_waits_for_pump_and_keeps_the_latest() -> None:
    hub = InMemoryHub()
    a, b = hub.client(), hub.client()
    got: list[tuple[str, bytes]] = []
    inline: list[bytes] = []
    sub = b.subscribe(K.all_poses(), lambda k, p: got.append((k, p)), deferred=2)
    b.subscribe(K.all_poses(), lambda k, p: inline.append(p))
    for n in range(3):
        a.publish(K.pose(n), b"%d" % n)
    assert got == [] and inline == [b"0", b"1", b"2"]
    assert a.pump() == 0  # another handle's ring is not a's to empty
    assert b.pump() == 2 and got == [(K.pose(1), b"1"), (K.pose(2), b"2")]
    assert b.pump() == 0
    a.publish(K.pose(5), b"5")
    sub.close()
    assert b.pump() == 0 and len(got) == 2  # closed: what waited is gone with it
    for bad in (-1, True, 1.5):
        with pytest.raises(ValueError, match="deferred = "):
            b.subscribe(K.all_poses(), lambda k, p: None, deferred=bad)  # type: ignore[arg-type]


def test_publish_requires_concrete_key() -> None:
    bus = InMemoryBus()
    with pytest.raises(ValueError, match="concrete"):
        bus.publish(K.all_poses(), b"x")


def test_nested_publish_is_depth_first() -> None:
    bus = InMemoryBus()
    order: list[str] = []

    def relay(k: str, p: bytes) -> None:
        order.append(f"relay {p.decode()}")
        if p == b"1":
            bus.publish("b", b"2")

    bus.subscribe("a", relay)
    bus.subscribe("b", lambda k, p: order.append(f"b {p.decode()}"))
    bus.subscribe("a", lambda k, p: order.append(f"a2 {p.decode()}"))
    bus.publish("a", b"1")
    assert order == ["relay 1", "b 2", "a2 1"]


def test_subscription_close_and_subscribe_during_delivery() -> None:
    bus = InMemoryBus()
    got: list[str] = []
    late: list[Subscription] = []
    s1 = bus.subscribe("k", lambda k, p: got.append("s1"))

    def add_one(k: str, p: bytes) -> None:
        got.append("adder")
        if not late:
            late.append(bus.subscribe("k", lambda k, p: got.append("late")))

    bus.subscribe("k", add_one)
    bus.publish("k", b"")
    assert got == ["s1", "adder"]  # a subscriber added during delivery waits for the next
    got.clear()
    s1.close()
    s1.close()  # idempotent
    bus.publish("k", b"")
    assert got == ["adder", "late"]


def test_close_removes_only_own_entities() -> None:
    hub = InMemoryHub()
    a, b = hub.client(), hub.client()
    got: list[str] = []
    a.subscribe("k", lambda k, p: got.append("a"))
    b.subscribe("k", lambda k, p: got.append("b"))
    a.close()
    a.close()
    b.publish("k", b"")
    assert got == ["b"] and a.closed
    for op in (
        lambda: a.publish("k", b""),
        lambda: a.subscribe("k", lambda k, p: None),
        lambda: a.query("q"),
        lambda: a.queryable("q", lambda k, p: b""),
        lambda: a.liveliness_token("t"),
        lambda: a.watch_liveliness("t", lambda k, v: None),
    ):
        with pytest.raises(BusClosedError):
            op()


def test_client_shares_hub_and_context_manager() -> None:
    a = InMemoryBus()
    got: list[bytes] = []
    with a.client() as b:
        assert b.hub is a.hub
        b.subscribe("k", lambda k, p: got.append(p))
        a.publish("k", b"1")
    a.publish("k", b"2")
    assert got == [b"1"]
    assert isinstance(InMemoryBus.create_hub(strict=False), InMemoryHub)


def test_strict_hub_raises_lenient_hub_counts() -> None:
    def bad(k: str, p: bytes) -> None:
        raise RuntimeError("boom")

    strict = InMemoryBus()
    strict.subscribe("k", bad)
    with pytest.raises(RuntimeError, match="boom"):
        strict.publish("k", b"")
    assert strict.callback_errors == 1

    lenient = InMemoryBus(InMemoryHub(strict=False))
    got: list[bytes] = []
    lenient.subscribe("k", bad)
    lenient.subscribe("k", lambda k, p: got.append(p))
    lenient.publish("k", b"x")
    assert got == [b"x"] and lenient.callback_errors == 1
    assert isinstance(lenient.hub.last_error, RuntimeError)


# ---------------------------------------------------------------- query/reply


def test_query_reply() -> None:
    hub = InMemoryHub()
    world, agent = hub.client(), hub.client()
    seen: list[tuple[str, bytes]] = []

    def obstacles(key: str, req: bytes) -> bytes:
        seen.append((key, req))
        return b"obs:" + req

    world.queryable(K.obstacles(), obstacles)
    world.queryable(K.slots(), lambda k, p: None)  # None: no reply
    assert agent.query(K.obstacles(), b"r1") == [b"obs:r1"]
    assert agent.query(K.obstacles()) == [b"obs:"]
    assert seen == [(K.obstacles(), b"r1"), (K.obstacles(), b"")]
    assert agent.query(K.slots()) == []
    assert agent.query(K.control()) == []
    assert agent.query("zenform/t/world/*") == [b"obs:"]  # wildcard query


def test_query_all_matching_in_order_and_wildcard_queryable() -> None:
    bus = InMemoryBus()
    q1 = bus.queryable("w/*", lambda k, p: f"star:{k}".encode())
    bus.queryable("w/a", lambda k, p: b"exact")
    assert bus.query("w/a") == [b"star:w/a", b"exact"]
    assert bus.query("w/b") == [b"star:w/b"]
    q1.close()
    assert bus.query("w/a") == [b"exact"]


def test_query_handler_error_lenient() -> None:
    bus = InMemoryBus(InMemoryHub(strict=False))
    bus.queryable("q", lambda k, p: 1 / 0)  # type: ignore[arg-type,return-value]
    bus.queryable("q", lambda k, p: b"ok")
    assert bus.query("q") == [b"ok"] and bus.callback_errors == 1


# ------------------------------------------------------------------ liveliness


def test_liveliness_history_and_changes() -> None:
    hub = InMemoryHub()
    r1, r2, world = hub.client(), hub.client(), hub.client()
    t1 = r1.liveliness_token(K.alive(1))
    events: list[tuple[str, bool]] = []
    world.watch_liveliness(K.all_alive(), lambda k, alive: events.append((k, alive)))
    assert events == [(K.alive(1), True)]  # history: already alive
    r2.liveliness_token(K.alive(2))
    r2.liveliness_token("zenform/other/robot/2/alive")  # not matching
    assert events[-1] == (K.alive(2), True) and len(events) == 2
    t1.close()
    t1.close()
    assert events[-1] == (K.alive(1), False)
    r2.close()  # closing a handle drops its tokens
    assert events[-1] == (K.alive(2), False) and len(events) == 4
    assert hub.alive_keys() == []


def test_liveliness_reference_counted_like_zenoh() -> None:
    hub = InMemoryHub()
    a, b, w = hub.client(), hub.client(), hub.client()
    events: list[tuple[str, bool]] = []
    w.watch_liveliness("t/**", lambda k, v: events.append((k, v)))
    ta = a.liveliness_token("t/1")
    b.liveliness_token("t/1")
    assert events == [("t/1", True)]
    ta.close()
    assert events == [("t/1", True)]
    b.close()
    assert events == [("t/1", True), ("t/1", False)]


def test_watcher_close_and_own_close() -> None:
    hub = InMemoryHub()
    a, w = hub.client(), hub.client()
    events: list[tuple[str, bool]] = []
    sub = w.watch_liveliness("t/*", lambda k, v: events.append((k, v)))
    a.liveliness_token("t/1")
    sub.close()
    a.close()
    assert events == [("t/1", True)]
    # a handle watching its own tokens does not get callbacks after its close
    own: list[tuple[str, bool]] = []
    w.watch_liveliness("t/*", lambda k, v: own.append((k, v)))
    w.liveliness_token("t/2")
    w.close()
    assert own == [("t/2", True)]


def test_liveliness_token_needs_concrete_key() -> None:
    with pytest.raises(ValueError):
        InMemoryBus().liveliness_token("t/*")
