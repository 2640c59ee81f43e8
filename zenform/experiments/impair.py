"""Network impairment at the application layer: delay, jitter, loss, bursts, duplicates.

Impairment is applied by every RECEIVING process to its own
incoming messages: on receipt it asks `Impairment.deliveries` after which
delays the message's copies are handed on ([] = lost, [d] = one copy, two
delays = duplicated) and parks them in a `DelayQueue` until they are due::

    imp = Impairment(sc.network, sc.seed, receiver=i)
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
from typing import Generic, TypeVar

import numpy as np

from zenform.config.network import (
    LOCKSTEP_EPS,
    PARETO_SHAPE,
    LinkParams,
    NetworkConfig,
    _is_int,
)
from zenform.config.seeding import rng_for

# --- the model ----------------------------------------------------------------------

_BLOCK = 256  # messages' worth of random numbers drawn at a time per stream
# Per message: uniforms [GE transition, loss, duplicate, reorder×2, jitter×2], normals ×2.
_N_UNIFORM, _N_NORMAL = 7, 2


class _Stream:
    __slots__ = ("bad", "base", "normals", "p", "pos", "rng", "uniforms")

    def __init__(self, p: LinkParams, rng: np.random.Generator | None) -> None:
        self.p = p
        self.rng = rng
        self.bad = False  # Gilbert–Elliott state; every stream starts good
        self.uniforms: list[list[float]] = []
        self.normals: list[list[float]] = []
        self.pos = 0  # in the block
        self.base = 0  # the index of the block's first message

    def _refill(self) -> None:
        assert self.rng is not None
        self.base += len(self.uniforms)
        self.uniforms = self.rng.random((_BLOCK, _N_UNIFORM)).tolist()
        self.normals = self.rng.standard_normal((_BLOCK, _N_NORMAL)).tolist()
        self.pos = 0

    def draw(self) -> tuple[list[float], list[float]]:
        """The next message's random numbers (drawn in blocks; the sequence is fixed)."""
        if self.pos == len(self.uniforms):
            self._refill()
        k = self.pos
        self.pos += 1
        return self.uniforms[k], self.normals[k]

    def skip_to(self, index: int) -> None:
        """Make message `index` of the sequence the next one drawn, passing over
        the messages before it as if they had come (their Gilbert–Elliott
        transitions included); an index already passed changes nothing."""
        p = self.p
        while self.base + self.pos < index:
            if self.pos == len(self.uniforms):
                self._refill()
            end = min(len(self.uniforms), index - self.base)
            if p.burst_p_enter > 0.0:
                for u in self.uniforms[self.pos : end]:
                    self.bad = u[0] >= p.burst_p_exit if self.bad else u[0] < p.burst_p_enter
            self.pos = end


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

    def deliveries(self, kind: str, sender: int | None, index: int | None = None) -> list[float]:
        """Delays (s) after which copies of this message are delivered.

        [] = lost, [d] = delivered once, [d1, d2] = duplicated (the model is
        time-invariant: the receipt time does not enter). With `index` (lockstep:
        the message's step) the message gets the index-th numbers of its stream,
        the earlier ones passed over if they never came: what happens to a
        message does not depend on which earlier ones this receiver heard
        (spatial interest routes a neighbour's poses only while it is near).
        """
        s = self._stream(kind, sender)
        p = s.p
        if s.rng is None:
            return [0.0]
        if index is not None:
            s.skip_to(index)
        u, z = s.draw()
        if p.burst_p_enter > 0.0:  # one Gilbert–Elliott transition per message
            s.bad = u[0] >= p.burst_p_exit if s.bad else u[0] < p.burst_p_enter
        if u[1] < (p.burst_loss if s.bad else p.loss):
            return []
        out = [_delay(p, u[5], z[0], u[3])]
        if u[2] < p.duplicate:
            out.append(_delay(p, u[6], z[1], u[4]))
        return out

    def deliveries_steps(
        self, kind: str, sender: int | None, dt: float, step: int | None = None
    ) -> list[int]:
        """`deliveries` for lockstep mode: delays rounded up to whole steps of `dt` (s).

        0 means "handled in the step it arrives"; draws come from the same
        stream as `deliveries`, the `step`-th message's (see there) if given.
        """
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt = {dt!r}: expected a number > 0")
        delays = self.deliveries(kind, sender, step)
        return [max(0, math.ceil(d / dt - LOCKSTEP_EPS)) for d in delays]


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
