"""Network impairment at the application layer: delay, jitter, loss, bursts, duplicates.

This machine's kernel has no netem, so every RECEIVING process impairs its own
incoming messages: on receipt it asks `Impairment.deliveries` after which
delays the message's copies are handed on ([] = lost, [d] = one copy, two
delays = duplicated) and parks them in a `DelayQueue` until they are due::

    imp = Impairment(parse_network(sc.extra.get("network")), sc.seed, receiver=i)
    queue = DelayQueue()
    ...
    for kind, key, payload, arrival in inbox.drain():  # the loop thread
        if imp.is_perfect:
            handle(kind, key, payload)
        else:
            queue.push((kind, key, payload), arrival, imp.deliveries(kind, j, arrival))
    for kind, key, payload in queue.pop_due(now):
        handle(kind, key, payload)

Lockstep mode uses `deliveries_steps` (whole steps) and integer step times.

Message kinds are "neighbour_pose" (agent j → agent i), "own_pose" (worldsim
→ agent i), "leader" (leader → agent i) and "command" (agent i → worldsim).

Parameters are resolved per (kind, receiver, sender), each layer overriding
single keys of the one before:

    defaults < [network] < kinds.<kind> < robots.<i> < robots.<i>.kinds.<kind>
             < [[network.links]] from = j, to = i (neighbour_pose only)

`burst` is merged key by key too (a layer may set only `burst.p_exit`).

The model, per stream (kind, sender) of one receiver, one message at a time:

* Gilbert–Elliott burst loss: one state transition per message (good → bad
  with `burst.p_enter`, bad → good with `burst.p_exit`; streams start good),
  then the message is lost with probability `burst.loss` in the bad state or
  `loss` in the good state. Without `burst` (p_enter = 0) that is plain
  Bernoulli loss with probability `loss`.
* a message that is not lost is duplicated with probability `duplicate`;
* each copy gets its own delay: `delay` plus jitter of spread `jitter`, by
  `jitter_dist`: "normal" N(delay, jitter²) clipped at 0 (as netem does);
  "uniform" on [delay - jitter, delay + jitter] clipped at 0; "exponential"
  delay + Exp(mean jitter); "pareto" delay + a Lomax (Pareto II, shape 3)
  of mean jitter, a heavy tail of finite variance (std √3·jitter);
* with probability `reorder` a copy gets `reorder_gap` extra, so it arrives
  after messages sent up to `reorder_gap` later.

Every stream draws from its own Generator, `rng_for(seed, "net", receiver,
kind, sender)`, so adding a stream never shifts another's draws. Each
message consumes a fixed set of random numbers whatever the outcome
(common random numbers): raising `loss` on the same seed only loses more
messages, never different ones, and switching `jitter_dist` leaves the
loss/duplicate/reorder pattern unchanged.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any, Generic, TypeVar

import numpy as np

from zenform.scenario import Scenario, ScenarioError
from zenform.seeding import rng_for

KINDS = ("neighbour_pose", "own_pose", "leader", "command")
JITTER_DISTS = ("normal", "uniform", "exponential", "pareto")
PARETO_SHAPE = 3.0
LINK_KIND = "neighbour_pose"  # the only kind [[network.links]] apply to
LOCKSTEP_EPS = 1e-9  # delays within this many steps of a whole step round down

# The keys every layer may set: TOML key -> (LinkParams field, kind of value).
_PARAM_KEYS = {
    "delay": "seconds",
    "jitter": "seconds",
    "jitter_dist": "dist",
    "loss": "probability",
    "duplicate": "probability",
    "reorder": "probability",
    "reorder_gap": "seconds",
}
_BURST_KEYS = {"p_enter": "burst_p_enter", "p_exit": "burst_p_exit", "loss": "burst_loss"}
_LAYER_KEYS = {*_PARAM_KEYS, "burst"}

Overrides = tuple[tuple[str, float | str], ...]
"""(LinkParams field name, value) pairs set by one layer, sorted by name."""


@dataclass(frozen=True)
class LinkParams:
    """Resolved impairment of one stream; the defaults are a perfect network.

    delay, jitter, reorder_gap in s; loss, duplicate, reorder and the burst
    (Gilbert–Elliott) transition/loss numbers are probabilities.
    """

    delay: float = 0.0
    jitter: float = 0.0
    jitter_dist: str = "normal"
    loss: float = 0.0
    burst_p_enter: float = 0.0
    burst_p_exit: float = 1.0
    burst_loss: float = 1.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_gap: float = 0.02

    @property
    def has_burst(self) -> bool:
        """True if the bad state can be entered and loses anything there."""
        return self.burst_p_enter > 0.0 and self.burst_loss > 0.0

    @property
    def is_perfect(self) -> bool:
        """True if every message is delivered once, at once: [0.0]."""
        return (
            self.delay == 0.0
            and self.jitter == 0.0
            and self.loss == 0.0
            and not self.has_burst
            and self.duplicate == 0.0
            and (self.reorder == 0.0 or self.reorder_gap == 0.0)
        )


PERFECT = LinkParams()
_FIELDS = {f.name for f in fields(LinkParams)}


@dataclass(frozen=True)
class NetworkConfig:
    """The parsed `[network]` section: one `Overrides` per layer (see the module doc).

    Immutable and hashable; `params` resolves and caches a stream's numbers.
    """

    base: Overrides = ()
    kinds: tuple[tuple[str, Overrides], ...] = ()
    robots: tuple[tuple[int, Overrides], ...] = ()
    robot_kinds: tuple[tuple[tuple[int, str], Overrides], ...] = ()
    links: tuple[tuple[tuple[int, int], Overrides], ...] = ()
    _cache: dict[tuple[Any, ...], LinkParams] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )
    _index: dict[str, dict[Any, Overrides]] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        self._index.update(
            kinds=dict(self.kinds),
            robots=dict(self.robots),
            robot_kinds=dict(self.robot_kinds),
            links=dict(self.links),
        )

    def params(self, kind: str, receiver: int | str | None, sender: int | None) -> LinkParams:
        """The resolved parameters of messages of `kind` from `sender` at `receiver`.

        `receiver` is a robot id, or e.g. "world"/None for a process that is no
        robot (only the top level and `kinds` apply); `sender` matters only for
        neighbour_pose, through [[network.links]].
        """
        robot = receiver if _is_int(receiver) else None
        links = self._index["links"]
        link = (sender, robot) if kind == LINK_KIND and (sender, robot) in links else None
        key = (kind, robot, link)
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        if kind not in KINDS:
            raise ValueError(f"unknown message kind {kind!r}; expected one of {list(KINDS)}")
        ix = self._index
        merged: dict[str, float | str] = dict(self.base)
        merged.update(ix["kinds"].get(kind, ()))
        if robot is not None:
            merged.update(ix["robots"].get(robot, ()))
            merged.update(ix["robot_kinds"].get((robot, kind), ()))
        if link is not None:
            merged.update(links[link])
        out = replace(PERFECT, **merged)  # type: ignore[arg-type]
        self._cache[key] = out
        return out

    def senders_with_links(self, receiver: int | str | None) -> tuple[int, ...]:
        """Robots whose neighbour_pose messages to `receiver` have a link override."""
        return tuple(sorted(a for (a, b), _ in self.links if b == receiver))

    def receivers(self) -> tuple[int, ...]:
        """Robots named anywhere in the config (others resolve like any unnamed robot)."""
        ids = {i for i, _ in self.robots} | {i for (i, _), _ in self.robot_kinds}
        return tuple(sorted(ids | {b for (_, b), _ in self.links}))

    def is_perfect_for(self, receiver: int | str | None) -> bool:
        """True if every stream into `receiver` is perfect."""
        senders = (None, *self.senders_with_links(receiver))
        return all(self.params(k, receiver, s).is_perfect for k in KINDS for s in senders)

    @property
    def is_perfect(self) -> bool:
        """True if every stream into every process is perfect."""
        return all(self.is_perfect_for(r) for r in (None, *self.receivers()))


# --- parsing ------------------------------------------------------------------------


def _fmt(v: Any) -> str:
    return repr(v) if not isinstance(v, str) else f'"{v}"'


def _fail(key: str, value: Any, expected: str) -> ScenarioError:
    return ScenarioError(f"{key} = {_fmt(value)}: expected {expected}")


def _table(v: Any, path: str, what: str = "a table") -> Mapping[Any, Any]:
    if not isinstance(v, Mapping):
        raise _fail(path, v, what)
    return v


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _number(v: Any, path: str, kind: str) -> float:
    if not isinstance(v, int | float) or isinstance(v, bool):
        raise _fail(path, v, "a number")
    f = float(v)
    if not math.isfinite(f):
        raise _fail(path, v, "a finite number")
    if kind == "probability" and not 0.0 <= f <= 1.0:
        raise _fail(path, v, "a probability in [0, 1]")
    if kind == "seconds" and f < 0.0:
        raise _fail(path, v, "a number >= 0")
    return f


def _robot_id(v: Any, path: str, n_robots: int | None) -> int:
    if not _is_int(v) or v < 0:
        raise _fail(path, v, "a robot id (an integer >= 0)")
    if n_robots is not None and v >= n_robots:
        raise _fail(path, v, f"a robot id in 0..{n_robots - 1} (the scenario has {n_robots})")
    return int(v)


def _robot_key(k: Any, path: str, n_robots: int | None) -> int:
    """A robot id given as a table key: "3" from TOML ([network.robots.3]) or 3 in code."""
    full = f"{path}.{k}"
    canonical = isinstance(k, str) and k.isascii() and k.isdigit() and str(int(k)) == k
    if not (_is_int(k) or canonical):
        raise ScenarioError(
            f"{full}: robot id {_fmt(k)} is not valid; expected an integer >= 0 as the key, "
            f"e.g. [{path}.3]"
        )
    i = int(k)
    if i < 0:
        raise ScenarioError(f"{full}: robot id {_fmt(k)} is negative; expected an integer >= 0")
    if n_robots is not None and i >= n_robots:
        raise ScenarioError(
            f"{full}: robot id {_fmt(k)} is out of range; expected 0..{n_robots - 1} "
            f"(the scenario has {n_robots} robots)"
        )
    return i


def _unknown(
    path: str, value: Any, allowed: set[str] | tuple[str, ...], what: str
) -> ScenarioError:
    return ScenarioError(
        f"{path} = {_fmt(value)}: unknown {what}; expected one of {sorted(allowed)}"
    )


def _layer(tbl: Mapping[Any, Any], path: str, extra: set[str]) -> Overrides:
    """The parameter keys of one layer (keys in `extra` are the caller's business)."""
    out: dict[str, float | str] = {}
    for k, v in tbl.items():
        full = f"{path}.{k}"
        if k in extra:
            continue
        if k not in _LAYER_KEYS:
            raise _unknown(full, v, _LAYER_KEYS | extra, "key")
        if k == "burst":
            burst = _table(v, full, "a table {p_enter, p_exit, loss}")
            for bk, bv in burst.items():
                if bk not in _BURST_KEYS:
                    raise _unknown(f"{full}.{bk}", bv, set(_BURST_KEYS), "key")
                out[_BURST_KEYS[bk]] = _number(bv, f"{full}.{bk}", "probability")
        elif _PARAM_KEYS[k] == "dist":
            if v not in JITTER_DISTS:
                raise _fail(full, v, f"one of {sorted(JITTER_DISTS)}")
            out[k] = v
        else:
            out[k] = _number(v, full, _PARAM_KEYS[k])
    assert set(out) <= _FIELDS
    return tuple(sorted(out.items()))


def _kinds(v: Any, path: str) -> dict[str, Overrides]:
    tbl = _table(v, path, "a table of message kinds, e.g. [network.kinds.leader]")
    out = {}
    for kind, sub in tbl.items():
        full = f"{path}.{kind}"
        if kind not in KINDS:
            raise _unknown(full, sub, KINDS, "message kind")
        out[kind] = _layer(_table(sub, full), full, set())
    return out


def parse_network(raw: Mapping[str, Any] | None, *, n_robots: int | None = None) -> NetworkConfig:
    """Validate a `[network]` table (as read from TOML); None or {} is a perfect network.

    With `n_robots`, robot ids in `robots` and `links` must also be < n_robots.
    Errors are `ScenarioError`s naming the full key path and quoting the value.
    """
    if raw is None:
        return NetworkConfig()
    tbl = _table(raw, "network")
    base = _layer(tbl, "network", {"kinds", "robots", "links"})
    kinds = _kinds(tbl["kinds"], "network.kinds") if "kinds" in tbl else {}

    robots: dict[int, Overrides] = {}
    robot_kinds: dict[tuple[int, str], Overrides] = {}
    for k, sub in _table(tbl.get("robots", {}), "network.robots").items():
        i = _robot_key(k, "network.robots", n_robots)
        full = f"network.robots.{k}"
        if i in robots:
            raise ScenarioError(f"{full}: robot {i} is given twice; expected one table per robot")
        sub = _table(sub, full)
        robots[i] = _layer(sub, full, {"kinds"})
        if "kinds" in sub:
            for kind, ov in _kinds(sub["kinds"], f"{full}.kinds").items():
                robot_kinds[(i, kind)] = ov

    links: dict[tuple[int, int], Overrides] = {}
    where: dict[tuple[int, int], str] = {}
    raw_links = tbl.get("links", [])
    if not isinstance(raw_links, list):
        raise _fail("network.links", raw_links, "an array of tables [[network.links]]")
    for n, link in enumerate(raw_links):
        full = f"network.links[{n}]"
        link = _table(link, full, "a table {from, to, ...overrides}")
        for end in ("from", "to"):
            if end not in link:
                raise ScenarioError(
                    f"{full}.{end} is missing: expected a robot id (an integer >= 0)"
                )
        a = _robot_id(link["from"], f"{full}.from", n_robots)
        b = _robot_id(link["to"], f"{full}.to", n_robots)
        if a == b:
            raise _fail(f"{full}.to", link["to"], f"a robot other than from = {a}")
        if (a, b) in links:
            raise _fail(
                f"{full}.to", link["to"], f"a link not already given (from {a} in {where[(a, b)]})"
            )
        links[(a, b)] = _layer(link, full, {"from", "to"})
        where[(a, b)] = full

    return NetworkConfig(
        base=base,
        kinds=tuple(sorted(kinds.items())),
        robots=tuple(sorted(robots.items())),
        robot_kinds=tuple(sorted(robot_kinds.items())),
        links=tuple(sorted(links.items())),
    )


def network_of(scenario: Scenario) -> NetworkConfig:
    """The `[network]` of a parsed `Scenario`, robot ids checked against its robots."""
    return parse_network(scenario.extra.get("network"), n_robots=scenario.n_robots)


# --- the model ----------------------------------------------------------------------

_BLOCK = 256  # messages' worth of random numbers drawn at a time per stream
# Per message: uniforms [GE transition, loss, duplicate, reorder×2, jitter×2], normals ×2.
_N_UNIFORM, _N_NORMAL = 7, 2


class _Stream:
    __slots__ = ("bad", "normals", "p", "pos", "rng", "uniforms")

    def __init__(self, p: LinkParams, rng: np.random.Generator | None) -> None:
        self.p = p
        self.rng = rng
        self.bad = False  # Gilbert–Elliott state; every stream starts good
        self.uniforms: list[list[float]] = []
        self.normals: list[list[float]] = []
        self.pos = 0

    def draw(self) -> tuple[list[float], list[float]]:
        """The next message's random numbers (drawn in blocks; the sequence is fixed)."""
        if self.pos == len(self.uniforms):
            assert self.rng is not None
            self.uniforms = self.rng.random((_BLOCK, _N_UNIFORM)).tolist()
            self.normals = self.rng.standard_normal((_BLOCK, _N_NORMAL)).tolist()
            self.pos = 0
        k = self.pos
        self.pos += 1
        return self.uniforms[k], self.normals[k]


def _delay(p: LinkParams, u: float, z: float, u_reorder: float) -> float:
    if p.jitter == 0.0:
        d = p.delay
    elif p.jitter_dist == "normal":
        d = max(0.0, p.delay + p.jitter * z)
    elif p.jitter_dist == "uniform":
        d = max(0.0, p.delay + p.jitter * (2.0 * u - 1.0))
    elif p.jitter_dist == "exponential":
        d = p.delay - p.jitter * math.log1p(-u)  # 1 - u in (0, 1]
    else:  # pareto: Lomax of shape a, scaled to mean jitter
        a = PARETO_SHAPE
        d = p.delay + p.jitter * (a - 1.0) * ((1.0 - u) ** (-1.0 / a) - 1.0)
    if u_reorder < p.reorder:
        d += p.reorder_gap
    return d


class Impairment:
    """The impairment of everything one process receives, seeded and deterministic.

    `receiver` is the robot id of an agent, or a name such as "world". The
    output depends only on (config, seed, receiver) and the order of calls
    per stream (kind, sender); streams are independent of each other.
    """

    def __init__(self, config: NetworkConfig, seed: int, receiver: int | str) -> None:
        if not _is_int(seed) or seed < 0:
            raise ValueError(f"seed = {seed!r}: expected an integer >= 0")
        if not (_is_int(receiver) and receiver >= 0) and not isinstance(receiver, str):
            raise ValueError(f"receiver = {receiver!r}: expected a robot id >= 0 or a name")
        self.config = config
        self.seed = seed
        self.receiver = receiver
        self._streams: dict[tuple[str, int | None], _Stream] = {}
        self._perfect = config.is_perfect_for(receiver)

    @property
    def is_perfect(self) -> bool:
        """True if every message this process receives is delivered once, at once."""
        return self._perfect

    def params(self, kind: str, sender: int | None) -> LinkParams:
        return self.config.params(kind, self.receiver, sender)

    def _stream(self, kind: str, sender: int | None) -> _Stream:
        s = self._streams.get((kind, sender))
        if s is None:
            p = self.params(kind, sender)
            rng = None
            if not p.is_perfect:
                sender_key = "-" if sender is None else sender
                rng = rng_for(self.seed, "net", self.receiver, kind, sender_key)
            s = self._streams[(kind, sender)] = _Stream(p, rng)
        return s

    def deliveries(self, kind: str, sender: int | None, t: float | None = None) -> list[float]:
        """Delays (s) after which copies of this message are delivered.

        [] = lost, [d] = delivered once, [d1, d2] = duplicated. `t` (the
        receipt time) is accepted for the callers' symmetry; the model is
        time-invariant and does not use it.
        """
        s = self._stream(kind, sender)
        p = s.p
        if s.rng is None:
            return [0.0]
        u, z = s.draw()
        if p.burst_p_enter > 0.0:  # one Gilbert–Elliott transition per message
            s.bad = u[0] >= p.burst_p_exit if s.bad else u[0] < p.burst_p_enter
        if u[1] < (p.burst_loss if s.bad else p.loss):
            return []
        out = [_delay(p, u[5], z[0], u[3])]
        if u[2] < p.duplicate:
            out.append(_delay(p, u[6], z[1], u[4]))
        return out

    def deliveries_steps(self, kind: str, sender: int | None, dt: float) -> list[int]:
        """`deliveries` for lockstep mode: delays rounded up to whole steps of `dt` (s).

        0 means "handled in the step it arrives"; draws come from the same
        stream as `deliveries`.
        """
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt = {dt!r}: expected a number > 0")
        return [max(0, math.ceil(d / dt - LOCKSTEP_EPS)) for d in self.deliveries(kind, sender)]


# --- the queue ----------------------------------------------------------------------

T = TypeVar("T")


class DelayQueue(Generic[T]):
    """Messages waiting for their delivery time: a heap of (deliver_at, seq, item).

    Times are floats (s, realtime) or ints (steps, lockstep), as long as one
    queue uses one of them. Items due at the same time come out in the order
    they were pushed. Not thread-safe: use it from the loop thread.
    """

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, T]] = []
        self._seq = itertools.count()

    def push(self, item: T, now: float, delays: list[float] | list[int]) -> None:
        """Queue one copy of `item` per delay, due at now + delay ([] queues nothing)."""
        for d in delays:
            if not d >= 0:  # also NaN
                raise ValueError(f"delay = {d!r}: expected a number >= 0")
            heapq.heappush(self._heap, (now + d, next(self._seq), item))

    def pop_due(self, now: float) -> list[T]:
        """Every item due at or before `now`, in delivery order."""
        out = []
        heap = self._heap
        while heap and heap[0][0] <= now:
            out.append(heapq.heappop(heap)[2])
        return out

    def next_due(self) -> float | None:
        """The earliest delivery time waiting, or None if the queue is empty."""
        return self._heap[0][0] if self._heap else None

    def __len__(self) -> int:
        return len(self._heap)
