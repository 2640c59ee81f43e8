"""zenform.transport.zenoh_bus over real Zenoh sessions on 127.0.0.1 (embedded router).

Every wait is a poll with a deadline; every session is closed in teardown.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from zenform.transport.base import Bus, BusClosedError
from zenform.transport.wire import Keys, Pose, decode, encode
from zenform.transport.zenoh_bus import (
    ZenohBus,
    add_zenoh_args,
    config_from_args,
    free_tcp_port,
    loopback_endpoint,
    make_config,
    open_bus,
    start_router,
)

pytestmark = pytest.mark.zenoh

WAIT = 5.0  # s, upper bound of every wait
K = Keys("zenform/ztest")


def wait_for(pred: Callable[[], bool], timeout: float = WAIT) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    ep = loopback_endpoint()
    bus = start_router([ep])
    try:
        yield ep
    finally:
        bus.close()


def client(ep: str, **kw: object) -> ZenohBus:
    return open_bus(make_config("client", connect=[ep], multicast=False), **kw)  # type: ignore[arg-type]


@pytest.fixture
def clients(router: str) -> Iterator[Callable[..., ZenohBus]]:
    """A factory of client buses connected to the router, all closed at teardown."""
    opened: list[ZenohBus] = []

    def make(**kw: object) -> ZenohBus:
        b = client(router, **kw)
        opened.append(b)
        return b

    try:
        yield make
    finally:
        for b in opened:
            b.close()


@pytest.fixture
def pair(clients: Callable[..., ZenohBus]) -> tuple[ZenohBus, ZenohBus]:
    """Two lossless clients: these tests are about routing, and with congestion
    "drop" a machine too busy to drain Zenoh's queue in time loses a burst of
    puts (the wildcard test lost some of its four in a `make test`; the drop tests
    below ask for it)."""
    return clients(congestion="block"), clients(congestion="block")


# ------------------------------------------------------------------ pub/sub


def test_is_a_bus(pair: tuple[ZenohBus, ZenohBus]) -> None:
    assert isinstance(pair[0], Bus)


def test_pub_sub_delivery(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    got: list[tuple[str, bytes]] = []
    b.subscribe(K.pose(1), lambda k, p: got.append((k, p)))
    assert a.wait_subscribers(K.pose(1), WAIT)
    msg = Pose(robot=1, step=2, t=0.02, x=1.0, y=2.0, theta=0.3)
    a.publish(K.pose(1), encode(msg))
    assert wait_for(lambda: len(got) == 1)
    key, data = got[0]
    assert key == K.pose(1) and type(data) is bytes
    p = decode(data, Pose, key)
    assert (p.robot, p.x, p.y, p.theta) == (1, 1.0, 2.0, 0.3)
    a.publish(K.pose(1), b"again")
    assert len(a._publishers) == 1  # publisher cached per key
    assert wait_for(lambda: len(got) == 2)


def test_wildcard_subscription(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    got: list[str] = []
    b.subscribe(K.all_poses(), lambda k, p: got.append(k))
    assert a.wait_subscribers(K.pose(7), WAIT)
    assert not a.has_subscribers(K.cmd(7))
    a.publish(K.cmd(7), b"c")
    for i in (7, 8, 9):
        a.publish(K.pose(i), b"p")
    assert wait_for(lambda: len(got) == 3)
    time.sleep(0.05)
    assert sorted(got) == [K.pose(7), K.pose(8), K.pose(9)]


def test_deferred_subscription_waits_for_pump_and_keeps_the_latest(
    clients: Callable[..., ZenohBus],
) -> None:
    # lossless puts: with "drop", a machine too busy to drain the queue within
    # zenoh's wait-before-drop loses some of the five (seen in CI)
    a, b = clients(congestion="block"), clients()
    got: list[bytes] = []
    thread: list[int] = []
    seen: list[bytes] = []

    def on(k: str, p: bytes) -> None:
        got.append(p)
        thread.append(threading.get_ident())

    sub = b.subscribe(K.all_poses(), on, deferred=3)
    witness = b.subscribe(K.pose(1), lambda k, p: seen.append(p))  # a callback subscriber
    assert a.wait_subscribers(K.pose(1), WAIT)
    for n in range(5):
        a.publish(K.pose(1), b"%d" % n)
    # b's session hands each sample to both its subscribers in one go: once the
    # witness has the last, the ring has been offered all five
    assert wait_for(lambda: seen == [b"0", b"1", b"2", b"3", b"4"]), seen
    time.sleep(0.05)
    witness.close()
    assert got == []
    assert b.pump() == 3 and got == [b"2", b"3", b"4"]  # the ring kept the newest
    assert set(thread) == {threading.get_ident()}  # handed over in the pumping thread
    assert b.pump() == 0
    sub.close()
    a.publish(K.pose(1), b"late")
    time.sleep(0.2)
    assert b.pump() == 0 and got == [b"2", b"3", b"4"]
    with pytest.raises(ValueError, match="deferred = -1"):
        b.subscribe(K.all_poses(), on, deferred=-1)


def test_callback_exception_is_counted_not_raised(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    got: list[bytes] = []

    def flaky(k: str, p: bytes) -> None:
        if p == b"bad":
            raise RuntimeError("boom")
        got.append(p)

    b.subscribe("zenform/ztest/flaky", flaky)
    assert a.wait_subscribers("zenform/ztest/flaky", WAIT)
    a.publish("zenform/ztest/flaky", b"bad")
    a.publish("zenform/ztest/flaky", b"good")
    assert wait_for(lambda: got == [b"good"])
    assert b.callback_errors == 1 and isinstance(b.last_error, RuntimeError)


def test_publish_options_and_closed_bus(clients: Callable[..., ZenohBus]) -> None:
    a = clients(congestion="block", express=False)
    b = clients()
    got: list[bytes] = []
    b.subscribe("zenform/ztest/opts", lambda k, p: got.append(p))
    assert a.wait_subscribers("zenform/ztest/opts", WAIT)
    a.publish("zenform/ztest/opts", b"x")
    assert wait_for(lambda: got == [b"x"])
    a.close()
    a.close()
    assert a.closed and a.session.is_closed()
    with pytest.raises(BusClosedError):
        a.publish("zenform/ztest/opts", b"y")
    with pytest.raises(ValueError, match="congestion"):
        ZenohBus(b.session, congestion="sometimes", owns_session=False)


def test_publish_rejects_wildcard_key(pair: tuple[ZenohBus, ZenohBus]) -> None:
    with pytest.raises(ValueError, match="concrete"):
        pair[0].publish(K.all_poses(), b"x")


# -------------------------------------------------------------- query/reply


def test_queryable_query_round_trip(pair: tuple[ZenohBus, ZenohBus]) -> None:
    world, agent = pair
    seen: list[tuple[str, bytes]] = []

    def obstacles(key: str, req: bytes) -> bytes:
        seen.append((key, req))
        return b"obs:" + req

    world.queryable(K.obstacles(), obstacles)
    world.queryable(K.slots(), lambda k, p: None)
    assert agent.wait_queryable(K.obstacles(), WAIT)
    assert agent.query(K.obstacles(), b"req", timeout=2.0) == [b"obs:req"]
    assert agent.query(K.obstacles(), timeout=2.0) == [b"obs:"]
    assert seen == [(K.obstacles(), b"req"), (K.obstacles(), b"")]
    assert agent.wait_queryable(K.slots(), WAIT)
    t0 = time.monotonic()
    assert agent.query(K.slots(), timeout=2.0) == []  # handler gave None: no reply
    assert agent.query(K.control(), timeout=2.0) == []  # nobody answers
    assert time.monotonic() - t0 < 2.0  # completes without waiting for the timeout


def test_query_wildcard_queryable_and_handler_error(pair: tuple[ZenohBus, ZenohBus]) -> None:
    world, agent = pair
    world.queryable("zenform/ztest/wq/*", lambda k, p: k.encode())
    world.queryable("zenform/ztest/err", lambda k, p: 1 / 0)  # type: ignore[arg-type,return-value]
    assert agent.wait_queryable("zenform/ztest/wq/a", WAIT)
    assert agent.query("zenform/ztest/wq/a", timeout=2.0) == [b"zenform/ztest/wq/a"]
    assert agent.wait_queryable("zenform/ztest/err", WAIT)
    t0 = time.monotonic()
    assert agent.query("zenform/ztest/err", timeout=2.0) == []  # an error reply, ignored
    assert time.monotonic() - t0 < 1.0  # the failed query is still finalised at once
    assert world.callback_errors == 1


def test_wait_queryable_times_out(pair: tuple[ZenohBus, ZenohBus]) -> None:
    t0 = time.monotonic()
    assert not pair[0].wait_queryable("zenform/ztest/nobody", 0.2)
    assert not pair[0].wait_subscribers("zenform/ztest/nobody", 0.2)
    assert time.monotonic() - t0 < 1.5


# --------------------------------------------------------------- liveliness


def test_liveliness_appears_and_disappears(clients: Callable[..., ZenohBus]) -> None:
    robot1, world = clients(), clients()
    tok = robot1.liveliness_token(K.alive(1))
    events: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on_alive(k: str, alive: bool) -> None:
        with lock:
            events.append((k, alive))

    # robot 1's token may not have reached the router yet: history, or a live PUT
    world.watch_liveliness(K.all_alive(), on_alive)
    assert wait_for(lambda: (K.alive(1), True) in events)
    robot2 = clients()
    robot2.liveliness_token(K.alive(2))
    assert wait_for(lambda: (K.alive(2), True) in events)
    robot2.session.close()  # a dying session drops its tokens
    assert wait_for(lambda: (K.alive(2), False) in events)
    tok.close()
    assert wait_for(lambda: (K.alive(1), False) in events)
    with lock:
        assert events.count((K.alive(1), True)) == 1 and len(events) == 4


def test_liveliness_history_reports_existing_tokens(clients: Callable[..., ZenohBus]) -> None:
    a, b = clients(), clients()
    a.liveliness_token(K.alive(5))
    # make sure the token is known network-wide before watching
    probe: list[tuple[str, bool]] = []
    a.watch_liveliness(K.alive(5), lambda k, v: probe.append((k, v)))
    assert wait_for(lambda: bool(probe))
    time.sleep(0.1)
    events: list[tuple[str, bool]] = []
    b.watch_liveliness(K.all_alive(), lambda k, v: events.append((k, v)))
    assert wait_for(lambda: events == [(K.alive(5), True)])


# ---------------------------------------------------------------- namespaces


def test_namespaces_are_isolated(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    k1, k2 = Keys("zenform/runA"), Keys("zenform/runB")
    seen1: list[str] = []
    seen2: list[str] = []
    b.subscribe(k1.everything(), lambda k, p: seen1.append(k))
    b.subscribe(k2.everything(), lambda k, p: seen2.append(k))
    alive1: list[str] = []
    b.watch_liveliness(k1.all_alive(), lambda k, v: alive1.append(k))
    a.queryable(k2.obstacles(), lambda k, p: b"B")
    assert a.wait_subscribers(k1.pose(1), WAIT) and a.wait_subscribers(k2.pose(1), WAIT)
    a.liveliness_token(k2.alive(1))
    for keys in (k1, k2):
        a.publish(keys.pose(1), b"p")
        a.publish(keys.clock(), b"c")
    assert wait_for(lambda: len(seen1) == 2 and len(seen2) == 2)
    assert b.wait_queryable(k2.obstacles(), WAIT)
    assert b.query(k1.obstacles(), timeout=1.0) == []
    assert b.query(k2.obstacles(), timeout=1.0) == [b"B"]
    time.sleep(0.1)
    assert sorted(seen1) == sorted([k1.pose(1), k1.clock()])
    assert sorted(seen2) == sorted([k2.pose(1), k2.clock()])
    assert alive1 == []


# ------------------------------------------------------------------- config


def test_args_and_config(tmp_path: Path) -> None:
    p = add_zenoh_args(argparse.ArgumentParser())
    ns = p.parse_args([])
    assert (ns.mode, ns.connect, ns.listen, ns.config, ns.cfg, ns.multicast_scouting) == (
        None,
        [],
        [],
        None,
        [],
        None,
    )
    conf = config_from_args(ns)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    ns = p.parse_args(
        [
            *("--mode", "client", "-e", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2"),
            *("-l", "tcp/127.0.0.1:3", "--multicast-scouting"),
        ]
    )
    conf = config_from_args(ns)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:3"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is True
    assert p.parse_args(["--no-multicast-scouting"]).multicast_scouting is False
    with pytest.raises(SystemExit):
        p.parse_args(["--mode", "satellite"])

    f = tmp_path / "z.json5"
    f.write_text(
        "{ mode: 'peer', // a JSON5 comment\n"
        "  scouting: { multicast: { enabled: true } },\n"
        "  connect: { endpoints: ['tcp/127.0.0.1:9'] } }\n"
    )
    conf = config_from_args(p.parse_args(["-c", str(f)]))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is True  # file kept
    conf = config_from_args(p.parse_args(["--config", str(f), "--no-multicast-scouting"]))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    # --cfg KEY:VALUE, as in zenoh-python's examples: VALUE is JSON5, applied last
    conf = config_from_args(
        p.parse_args(
            ["-c", str(f), "--cfg", "transport/unicast/max_links:3", "--cfg", "mode:'client'"]
        )
    )
    assert json.loads(conf.get_json("transport/unicast/max_links")) == 3
    assert json.loads(conf.get_json("mode")) == "client"
    for bad in ("no-colon", "transport/unicast/max_links:", ":3"):
        with pytest.raises(ValueError, match="KEY:VALUE"):
            config_from_args(p.parse_args(["--cfg", bad]))
    with pytest.raises(ValueError, match="max_links"):
        config_from_args(p.parse_args(["--cfg", "transport/unicast/max_links:'many'"]))

    conf = make_config(
        "router", listen=["tcp/127.0.0.1:4"], extra={"transport/unicast/max_links": 2}
    )
    assert json.loads(conf.get_json("transport/unicast/max_links")) == 2
    with pytest.raises(ValueError, match="mode"):
        make_config("satellite")


def test_free_tcp_port() -> None:
    port = free_tcp_port()
    assert 0 < port < 65536
    assert loopback_endpoint(port) == f"tcp/127.0.0.1:{port}"


def test_open_bus_fails_fast_without_router_then_retries() -> None:
    ep = loopback_endpoint()
    conf = make_config("client", connect=[ep])
    t0 = time.monotonic()
    with pytest.raises(Exception, match="connect"):
        open_bus(conf, connect_timeout=0.3)
    assert time.monotonic() - t0 < 3.0

    started: list[ZenohBus] = []

    def later() -> None:
        time.sleep(0.2)
        started.append(start_router([ep]))

    th = threading.Thread(target=later)
    th.start()
    bus = None
    try:
        bus = open_bus(make_config("client", connect=[ep]), connect_timeout=WAIT)
        assert bus.session.info.routers_zid()
    finally:
        th.join(WAIT)
        if bus is not None:
            bus.close()
        for r in started:
            r.close()


def test_start_router_needs_an_endpoint() -> None:
    with pytest.raises(ValueError, match="listen"):
        start_router([])


def test_a_session_close_that_times_out_is_a_warning_not_a_traceback(caplog):
    """50 clients of the launcher's router that never read made its session's
    close raise "close operation timed out", after a complete run: the
    launcher then exited 1 with a traceback instead of its summary."""
    import zenoh

    class Stuck:
        def close(self) -> None:
            raise zenoh.ZError("close operation timed out")

    bus = ZenohBus(Stuck())  # type: ignore[arg-type]
    with caplog.at_level("WARNING"):
        bus.close()
    assert bus.closed and "close operation timed out" in caplog.text
