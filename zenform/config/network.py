"""The `[network]` section: per-stream impairment parameters, parsed once.

The layers and the model they feed are described in zenform.experiments.impair;
this module only turns the TOML table into frozen, hashable values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

from zenform.config.errors import ScenarioError, fail, fmt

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

    @property
    def max_hold(self) -> float:
        """The longest a copy can be held, s: delay, the jitter's bound (inf for
        the unbounded "normal", "exponential" and "pareto"), the reorder gap."""
        jitter = 0.0
        if self.jitter > 0.0:
            jitter = self.jitter if self.jitter_dist == "uniform" else math.inf
        gap = self.reorder_gap if self.reorder > 0.0 else 0.0
        return self.delay + jitter + gap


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
        return all(p.is_perfect for kind in KINDS for p in self.streams(kind))

    def streams(self, kind: str) -> list[LinkParams]:
        """The parameters of every distinct stream of `kind` into any process."""
        out = []
        for r in (None, *self.receivers()):
            for sender in (None, *self.senders_with_links(r)):
                out.append(self.params(kind, r, sender))
        return out

    def max_hold(self, kind: str) -> float:
        """The longest any message of `kind` can be held (LinkParams.max_hold), s."""
        return max(p.max_hold for p in self.streams(kind))

    def likely_hold(self, kinds: tuple[str, ...]) -> float:
        """A hold that messages of these kinds practically never exceed, s:
        max_hold, with an unbounded jitter taken at 6 times its scale."""
        out = 0.0
        for kind in kinds:
            for p in self.streams(kind):
                jitter = p.jitter * (1.0 if p.jitter_dist == "uniform" else 6.0)
                out = max(out, p.delay + jitter + (p.reorder_gap if p.reorder > 0.0 else 0.0))
        return out


# --- parsing ------------------------------------------------------------------------


def _table(v: Any, path: str, what: str = "a table") -> Mapping[Any, Any]:
    if not isinstance(v, Mapping):
        raise fail(path, v, what)
    return v


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _number(v: Any, path: str, kind: str) -> float:
    if not isinstance(v, int | float) or isinstance(v, bool):
        raise fail(path, v, "a number")
    f = float(v)
    if not math.isfinite(f):
        raise fail(path, v, "a finite number")
    if kind == "probability" and not 0.0 <= f <= 1.0:
        raise fail(path, v, "a probability in [0, 1]")
    if kind == "seconds" and f < 0.0:
        raise fail(path, v, "a number >= 0")
    return f


def _robot_id(v: Any, path: str, n_robots: int | None) -> int:
    if not _is_int(v) or v < 0:
        raise fail(path, v, "a robot id (an integer >= 0)")
    if n_robots is not None and v >= n_robots:
        raise fail(path, v, f"a robot id in 0..{n_robots - 1} (the scenario has {n_robots})")
    return int(v)


def _robot_key(k: Any, path: str, n_robots: int | None) -> int:
    """A robot id given as a table key: "3" from TOML ([network.robots.3]) or 3 in code."""
    full = f"{path}.{k}"
    canonical = isinstance(k, str) and k.isascii() and k.isdigit() and str(int(k)) == k
    if not (_is_int(k) or canonical):
        raise ScenarioError(
            f"{full}: robot id {fmt(k)} is not valid; expected an integer >= 0 as the key, "
            f"e.g. [{path}.3]"
        )
    i = int(k)
    if i < 0:
        raise ScenarioError(f"{full}: robot id {fmt(k)} is negative; expected an integer >= 0")
    if n_robots is not None and i >= n_robots:
        raise ScenarioError(
            f"{full}: robot id {fmt(k)} is out of range; expected 0..{n_robots - 1} "
            f"(the scenario has {n_robots} robots)"
        )
    return i


def _unknown(
    path: str, value: Any, allowed: set[str] | tuple[str, ...], what: str
) -> ScenarioError:
    return ScenarioError(
        f"{path} = {fmt(value)}: unknown {what}; expected one of {sorted(allowed)}"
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
                raise fail(full, v, f"one of {sorted(JITTER_DISTS)}")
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
        raise fail("network.links", raw_links, "an array of tables [[network.links]]")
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
            raise fail(f"{full}.to", link["to"], f"a robot other than from = {a}")
        if (a, b) in links:
            raise fail(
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
