"""The Bus over Eclipse Zenoh 1.x; THE ONLY module of the project that imports zenoh.

`ZenohBus(session)` implements `zenform.transport.memory.Bus`:

* publish: one Publisher cached per key, congestion control DROP and express
  (no batching) by default, for latency; both configurable;
* subscribe(..., deferred=n): a ring channel of the latest n samples that
  `pump()` empties in the caller's thread, so a node reading its inputs at
  its ticks costs no Python thread wake-up per sample;
* subscribe / watch_liveliness: callback subscribers; a user callback never
  raises into a zenoh thread (exceptions are counted in `callback_errors` and
  the first few logged);
* queryable: handler(query_key, request) -> reply payload or None;
* query: session.get(...) to ALL matching queryables, no consolidation,
  replies collected until the query completes or `timeout` (s) passes;
* liveliness_token / watch_liveliness: session.liveliness() tokens and a
  subscriber with history=True, so tokens alive before the watch are reported
  (PUT -> alive=True, DELETE -> alive=False).

Configuration helpers mirror zenoh-python's examples (`add_zenoh_args`,
`config_from_args`, `make_config`), with multicast scouting OFF by default;
`start_router` embeds a router in-process so no external zenohd is needed.

Do not call `query` from inside a bus callback: callbacks run on zenoh's
threads and a blocking get there can stall delivery.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import zenoh

from zenform.transport.base import (
    BusClosedError,
    LivelinessCallback,
    QueryHandler,
    SampleCallback,
    Subscription,
    check_deferred,
    check_key,
    is_concrete,
)

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")
ZenohConfig = zenoh.Config  # for the programs' typed main(conf, ns): they never import zenoh
_LOGGED_ERRORS = 10  # log the first N callback exceptions, then only count

_CONGESTION = {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}

# Zenoh runs its I/O on tokio runtimes it starts on first use (app, acc, net, and rx
# and tx for its links: a thread or more each), set only by this environment
# variable (RON). A node process holds one session moving a few small messages per
# tick: one thread for all of them wakes fewer threads per message, and at N = 15 on
# two cores that cut the CPU and halved the sense→act p99 (docs/performance.md).
# Set by the node programs (zenform.nodes.program.run_main), not for a process
# of several sessions or a router: a DROP publication waits at
# most 1 ms for its queue, and one thread busy with the other sessions' traffic
# then drops it (seen in tests/test_zenoh_bus.py's one-process router and clients).
ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"
ONE_THREAD_RUNTIME = (
    "(rx: (handover: app), tx: (handover: app), net: (handover: app), acc: (handover: app))"
)


# worldsim answers queries (world/time, world/slots, world/run, world/obstacles).
# With one runtime thread, the thread that hands a query over and sends its
# answer and final message is also the only one that empties the send queue and
# reads the socket. A flood of ~3,700 queries a second filled the queue: that
# thread then waited on it and nothing else ran (worldsim's socket held 335 kB
# unread, its send queue was empty), and after zenoh's 5 s block timeout zenoh
# closed the session ("Unable to push non droppable network message"). Here
# sending (tx) keeps zenoh's own runtime, so the queue it waits on always drains.
# Two app threads sharing everything were not enough with a core busy
# (README, "Hostile input"; tests/test_hostile.py's query flood).
QUERYABLE_RUNTIME = "(rx: (handover: app), net: (handover: app), acc: (handover: app))"


def use_runtime(runtime: str = ONE_THREAD_RUNTIME) -> None:
    """A node process's Zenoh runtime (one thread by default), unless
    ZENOH_RUNTIME is set already. Effective only before the process's first
    session; the processes it starts inherit it."""
    os.environ.setdefault(ZENOH_RUNTIME_ENV, runtime)


class _Declared:
    """A Subscription wrapping one zenoh entity (subscriber, queryable, token)."""

    __slots__ = ("_bus", "_done", "_entity")

    def __init__(self, bus: ZenohBus, entity: Any):
        self._bus = bus
        self._entity = entity
        self._done = False

    def close(self) -> None:
        if self._done:
            return
        self._done = True
        self._bus._forget(self)
        try:
            self._entity.undeclare()
        except Exception:  # session already closed: undeclare is moot
            log.debug("undeclare failed", exc_info=True)


class ZenohBus:
    """A Bus over one zenoh.Session.

    congestion: "drop" (default) or "block" for publications; express=True
    sends each publication at once instead of batching; priority a
    zenoh.Priority or None (default DATA). owns_session: close() also closes
    the session.
    """

    def __init__(
        self,
        session: zenoh.Session,
        *,
        congestion: str = "drop",
        express: bool = True,
        priority: zenoh.Priority | None = None,
        owns_session: bool = True,
    ):
        if congestion not in _CONGESTION:
            raise ValueError(f"congestion = {congestion!r}: expected one of {sorted(_CONGESTION)}")
        self.session = session
        self.congestion = congestion
        self.express = express
        self.priority = priority
        self.owns_session = owns_session
        self.callback_errors = 0
        self.last_error: BaseException | None = None
        self._lock = threading.Lock()
        self._closed = False
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: set[_Declared] = set()
        self._rings: dict[_Declared, tuple[Any, Callable[[Any], None], int]] = {}
        # pumps that found a deferred ring full: zenoh's RingChannel overwrites its
        # oldest sample without telling, so this counts the times samples may have
        # been lost, not how many (the step gaps of zenform.transport.wire.GapCounter
        # count those on the streams of one message per step)
        self.ring_overflow = 0

    # -- plumbing
    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosedError("bus is closed")

    def _error(self, where: str, e: BaseException) -> None:
        with self._lock:
            self.callback_errors += 1
            self.last_error = e
            n = self.callback_errors
        if n <= _LOGGED_ERRORS:
            log.warning("exception in %s callback (%d so far)", where, n, exc_info=e)

    def _keep(self, entity: Any) -> _Declared:
        d = _Declared(self, entity)
        with self._lock:
            self._declared.add(d)
        return d

    def _forget(self, d: _Declared) -> None:
        with self._lock:
            self._declared.discard(d)
            self._rings.pop(d, None)

    # -- pub/sub
    def _publisher(self, key: str) -> zenoh.Publisher:
        with self._lock:
            pub = self._publishers.get(key)
        if pub is not None:
            return pub
        check_key(key)
        kw: dict[str, Any] = {"congestion_control": _CONGESTION[self.congestion]}
        kw["express"] = self.express
        if self.priority is not None:
            kw["priority"] = self.priority
        pub = self.session.declare_publisher(key, **kw)
        with self._lock:
            if self._closed:
                pub.undeclare()
                raise BusClosedError("bus is closed")
            old = self._publishers.setdefault(key, pub)
        if old is not pub:  # another thread won the race
            pub.undeclare()
        return old

    def publish(self, key: str, payload: bytes) -> None:
        self._check_open()
        self._publisher(key).put(bytes(payload))

    def has_subscribers(self, key: str) -> bool:
        """True once some subscriber matching the concrete key is known here."""
        self._check_open()
        return bool(self._publisher(key).matching_status.matching)

    def wait_subscribers(self, key: str, timeout: float = 5.0) -> bool:
        """Poll until a subscriber matches key (declarations propagate
        asynchronously, a put right after a remote subscribe may be lost)."""
        deadline = time.monotonic() + timeout
        while not self.has_subscribers(key):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def subscribe(
        self, key_expr: str, callback: SampleCallback, *, deferred: int = 0
    ) -> Subscription:
        self._check_open()
        deferred = check_deferred(deferred)

        def on_sample(sample: zenoh.Sample) -> None:
            if self._closed or sample.kind != zenoh.SampleKind.PUT:
                return
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception as e:
                self._error(f"subscriber {key_expr!r}", e)

        if not deferred:
            # a Python callback: zenoh hands each sample to a thread of its own
            return self._keep(self.session.declare_subscriber(key_expr, on_sample))
        # a ring zenoh fills without waking any Python thread; pump() empties it
        sub = self.session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(deferred))
        d = self._keep(sub)
        with self._lock:
            self._rings[d] = (sub, on_sample, deferred)
        return d

    def pump(self) -> int:
        with self._lock:
            rings = list(self._rings.items())
        n = 0
        for d, (sub, on_sample, size) in rings:
            # at most two ringfuls: a publisher faster than us cannot keep us here
            got = 0
            for _ in range(2 * size):
                if d._done:
                    break
                sample = sub.try_recv()
                if sample is None:
                    break
                on_sample(sample)
                got += 1
            if got >= size:
                self.ring_overflow += 1
            n += got
        return n

    # -- query/reply
    def queryable(self, key: str, handler: QueryHandler) -> Subscription:
        self._check_open()
        concrete = is_concrete(key)

        def on_query(query: zenoh.Query) -> None:
            # drop() the query on exit, whatever happens: the querier waits for
            # finalisation (a traceback kept in last_error would otherwise hold
            # the query alive and the querier would wait for its timeout)
            with query:
                if self._closed:
                    return
                try:
                    qkey = str(query.key_expr)
                    req = query.payload
                    reply = handler(qkey, req.to_bytes() if req is not None else b"")
                    if reply is not None:
                        # replies must intersect the query: answer on our own key
                        # if concrete, else on the query's key expression
                        query.reply(key if concrete else qkey, bytes(reply))
                except Exception as e:
                    self._error(f"queryable {key!r}", e)
                    try:
                        query.reply_err(f"{type(e).__name__} in queryable".encode())
                    except Exception:
                        log.debug("reply_err failed", exc_info=True)

        return self._keep(self.session.declare_queryable(key, on_query))

    def query(self, key: str, payload: bytes = b"", timeout: float = 1.0) -> list[bytes]:
        """Payloads of the OK replies of all matching queryables, within timeout (s)."""
        self._check_open()
        replies = self.session.get(
            key,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=float(timeout),
            payload=bytes(payload) if payload else None,
        )
        out: list[bytes] = []
        for reply in replies:  # ends when the query completes or times out
            ok = reply.ok
            if ok is not None:
                out.append(ok.payload.to_bytes())
            else:
                log.debug("query %r: error reply %r", key, reply.err)
        return out

    def wait_queryable(self, key: str, timeout: float = 5.0) -> bool:
        """Poll until some queryable matching key is known here."""
        self._check_open()
        querier = self.session.declare_querier(key, target=zenoh.QueryTarget.ALL)
        try:
            deadline = time.monotonic() + timeout
            while not querier.matching_status.matching:
                if time.monotonic() >= deadline:
                    return False
                time.sleep(0.005)
            return True
        finally:
            querier.undeclare()

    # -- liveliness
    def liveliness_token(self, key: str) -> Subscription:
        self._check_open()
        check_key(key)
        return self._keep(self.session.liveliness().declare_token(key))

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        self._check_open()

        def on_sample(sample: zenoh.Sample) -> None:
            if self._closed:
                return
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception as e:
                self._error(f"liveliness {key_expr!r}", e)

        sub = self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        return self._keep(sub)

    # -- lifetime
    def close(self) -> None:
        """Undeclare everything, then close the session if we own it (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            declared = list(self._declared)
            pubs = list(self._publishers.values())
            self._publishers.clear()
        for d in declared:
            d.close()
        for p in pubs:
            try:
                p.undeclare()
            except Exception:
                log.debug("publisher undeclare failed", exc_info=True)
        if self.owns_session:
            try:
                self.session.close()
            except zenoh.ZError as e:
                # "close operation timed out": 50 clients of the launcher's router
                # that never read made its close give up, and the traceback then
                # cost a complete run its exit status, metrics table and run.rrd
                log.warning("zenoh session close: %s", e)

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -------------------------------------------------------------------- config


def add_zenoh_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The Zenoh flags of every zenform program, with zenoh-python's examples' meanings."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("-m", "--mode", choices=MODES, default=None, help="the Zenoh session mode")
    g.add_argument(
        "-e",
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=[],
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    g.add_argument(
        "-l",
        "--listen",
        metavar="ENDPOINT",
        action="append",
        default=[],
        help="endpoint to listen on, e.g. tcp/127.0.0.1:0 (repeatable)",
    )
    g.add_argument(
        "-c", "--config", dest="config", metavar="FILE", help="a Zenoh JSON5 config file"
    )
    g.add_argument(
        "--cfg",
        dest="cfg",
        metavar="KEY:VALUE",
        action="append",
        default=[],
        help="a config change as KEY:VALUE, KEY a config path and VALUE JSON5, e.g. "
        "--cfg='transport/unicast/max_links:2' (repeatable)",
    )
    g.add_argument(
        "--no-multicast-scouting",
        dest="multicast_scouting",
        action="store_false",
        default=None,
        help="disable multicast scouting (the default unless -c/--config is given)",
    )
    g.add_argument(
        "--multicast-scouting",
        dest="multicast_scouting",
        action="store_true",
        help="enable multicast scouting",
    )
    return parser


def parse_cfg(items: Iterable[str]) -> dict[str, Any]:
    """--cfg KEY:VALUE pairs as {KEY: VALUE}; VALUE is JSON5, handed to Zenoh as text."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition(":")
        if not sep or not key or not value:
            raise ValueError(
                f'--cfg "{item}": expected KEY:VALUE, e.g. transport/unicast/max_links:2'
            )
        out[key] = _Json5(value)
    return out


class _Json5(str):
    """A config value given as JSON5 text (inserted as is, not JSON-encoded again)."""


def make_config(
    mode: str | None = None,
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    config_file: str | Path | None = None,
    multicast: bool | None = False,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A zenoh.Config: config_file (or defaults), then the given overrides.

    Empty connect/listen leave the file's (or Zenoh's) endpoints alone;
    multicast=None leaves scouting/multicast/enabled alone; extra maps config
    paths (e.g. "transport/unicast/max_links") to JSON-serialisable values
    (or JSON5 text from --cfg).
    """
    if mode is not None and mode not in MODES:
        raise ValueError(f'--mode "{mode}": expected one of {", ".join(MODES)}')
    conf = zenoh.Config()
    if config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as exc:
            raise ValueError(
                f'--config "{config_file}": {zenoh_reason(exc)}; expected a Zenoh JSON5 config file'
            ) from None
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    connect, listen = list(connect), list(listen)
    for flag, key, endpoints in (("--connect", "connect", connect), ("--listen", "listen", listen)):
        if endpoints:
            try:
                conf.insert_json5(f"{key}/endpoints", json.dumps(endpoints))
            except zenoh.ZError as exc:
                raise ValueError(
                    f'{flag} "{" ".join(endpoints)}": {zenoh_reason(exc)}; '
                    "expected e.g. tcp/127.0.0.1:7447"
                ) from None
    if multicast is not None:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    for k, v in (extra or {}).items():
        try:
            conf.insert_json5(k, v if isinstance(v, _Json5) else json.dumps(v))
        except zenoh.ZError as exc:
            raise ValueError(f'--cfg "{k}:{v}": {exc}') from None
    return conf


def config_from_args(
    ns: argparse.Namespace, extra: Mapping[str, Any] | None = None
) -> zenoh.Config:
    """The config for flags added by add_zenoh_args (extra: further overrides,
    e.g. a secured run's TLS and credentials; --cfg pairs are applied last).

    Multicast scouting is off unless --multicast-scouting; with -c/--config and
    neither flag, the file's setting is kept.
    """
    multicast = ns.multicast_scouting
    if multicast is None and ns.config is None:
        multicast = False
    settings = {**(extra or {}), **parse_cfg(ns.cfg or ())}
    return make_config(ns.mode, ns.connect or (), ns.listen or (), ns.config, multicast, settings)


_log_ready = False


def init_log() -> None:
    """Zenoh's own log as RUST_LOG says (errors only by default), once per process."""
    global _log_ready
    if not _log_ready:
        zenoh.init_log_from_env_or("error")
        _log_ready = True


def zenoh_reason(exc: BaseException) -> str:
    """A zenoh error's message for a user: without the Rust source locations
    and the JSON5 wrapper that zenoh appends, on one line."""
    text = str(exc)
    inner = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text)
    if inner:
        text = inner.group(1)
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", text)
    return " ".join(text.split()).rstrip(".")


class OpenError(ConnectionError):
    """A Zenoh session that could not be opened (an endpoint in use or not
    reachable, a bad address): zenoh's reason, as zenoh_reason says it. The
    launcher and the node programs catch it by this name, since only this module
    imports zenoh (tests/test_layout.py); as an OSError it is one line of error."""


def open_bus(config: zenoh.Config, *, connect_timeout: float = 0.0, **bus_kwargs: Any) -> ZenohBus:
    """Open a session and wrap it; retry for up to connect_timeout (s) if the
    session cannot reach its router/peers yet (a client fails at once).

    Raises OpenError once the time is up. A wait of seconds is said once on
    stderr, so that a process waiting for a router that is not there does not
    look hung (a node started before its router, as docker compose may).
    """
    init_log()
    deadline = time.monotonic() + connect_timeout
    delay = 0.05
    said = False
    while True:
        try:
            session = zenoh.open(config)
            break
        except zenoh.ZError as exc:
            # only a router not there (yet) is worth waiting for: a bad certificate
            # or config is no better in a minute
            unreachable = zenoh_reason(exc).startswith("Unable to connect")
            if not unreachable or time.monotonic() + delay > deadline:
                raise OpenError(zenoh_reason(exc)) from None
            if not said and connect_timeout >= 5.0:
                where = config.get_json("connect/endpoints")
                log.warning(
                    "zenoh: %s; trying again for up to %g s (connect endpoints: %s)",
                    zenoh_reason(exc),
                    connect_timeout,
                    where,
                )
                said = True
            time.sleep(delay)
            delay = min(delay * 2, 0.5)
    return ZenohBus(session, **bus_kwargs)


def start_router(
    listen: Iterable[str], *, multicast: bool = False, extra: Mapping[str, Any] | None = None
) -> ZenohBus:
    """An embedded Zenoh router listening on `listen` (e.g. tcp/127.0.0.1:7447).

    The returned bus owns the router session: close() stops the router.
    zenoh.open of a router waits scouting/delay (500 ms by default) before
    returning; with multicast off there is nothing to scout, so the delay is
    set to 0 unless `extra` says otherwise.
    """
    listen = list(listen)
    if not listen:
        raise ValueError("listen: expected at least one endpoint for the router")
    settings: dict[str, Any] = {} if multicast else {"scouting/delay": 0}
    settings.update(extra or {})
    return open_bus(make_config("router", listen=listen, multicast=multicast, extra=settings))


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on host right now (bind port 0, then release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int | None = None) -> str:
    """tcp/127.0.0.1:<port> (a free port if None)."""
    return f"tcp/127.0.0.1:{free_tcp_port() if port is None else port}"
