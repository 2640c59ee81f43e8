"""The application-layer network impairment: parsing, resolution, statistics, queue.

Statistical checks use a fixed seed (so they are deterministic) and
tolerances of about 4 standard errors derived from the distribution under
test, so a correct model passes for essentially any seed.
"""

from __future__ import annotations

import math
import tomllib
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.conftest import small_raw
from zenform.config.network import KINDS, PERFECT, LinkParams, NetworkConfig, parse_network
from zenform.config.scenario import ScenarioError, apply_overrides, parse_scenario
from zenform.experiments.impair import DelayQueue, Impairment

Z = 4.0  # tolerance in standard errors


def draw(
    raw: dict[str, Any],
    n: int,
    *,
    seed: int = 7,
    receiver: int | str = 0,
    kind: str = "neighbour_pose",
    sender: int | None = 1,
) -> list[list[float]]:
    imp = Impairment(parse_network(raw), seed, receiver)
    return [imp.deliveries(kind, sender) for k in range(n)]


def binom_tol(p: float, n: int) -> float:
    return Z * math.sqrt(p * (1.0 - p) / n)


# --- parsing --------------------------------------------------------------------------


def test_none_and_empty_are_perfect_defaults() -> None:
    for raw in (None, {}):
        cfg = parse_network(raw)
        assert cfg == NetworkConfig()
        assert cfg.is_perfect
        assert cfg.params("leader", 0, None) == PERFECT == LinkParams()


def test_full_toml_section_parses() -> None:
    text = """
    [network]
    delay = 0.05
    jitter = 0.01
    jitter_dist = "uniform"
    loss = 0.1
    burst = { p_enter = 0.01, p_exit = 0.3, loss = 1.0 }
    duplicate = 0.01
    reorder = 0.0
    reorder_gap = 0.02
    [network.kinds.neighbour_pose]
    delay = 0.1
    [network.robots.3]
    loss = 0.5
    [network.robots.3.kinds.leader]
    jitter = 0
    [[network.links]]
    from = 2
    to = 5
    loss = 1.0
    """
    cfg = parse_network(tomllib.loads(text)["network"])
    p = cfg.params("neighbour_pose", 0, 1)
    assert p == LinkParams(
        delay=0.1,
        jitter=0.01,
        jitter_dist="uniform",
        loss=0.1,
        burst_p_enter=0.01,
        burst_p_exit=0.3,
        burst_loss=1.0,
        duplicate=0.01,
        reorder=0.0,
        reorder_gap=0.02,
    )
    assert cfg.params("leader", 3, None).jitter == 0.0
    assert cfg.params("leader", 3, None).loss == 0.5
    assert cfg.params("neighbour_pose", 5, 2).loss == 1.0
    assert isinstance(cfg.params("own_pose", 0, None).delay, float)
    assert hash(cfg) == hash(parse_network(tomllib.loads(text)["network"]))


def test_integer_values_become_floats_and_int_robot_keys_work() -> None:
    cfg = parse_network({"delay": 1, "robots": {4: {"loss": 1}}})
    assert cfg.params("leader", 4, None) == LinkParams(delay=1.0, loss=1.0)


BAD: list[tuple[dict[str, Any], int | None, str]] = [
    ({"delay": -1}, None, "network.delay = -1: expected a number >= 0"),
    ({"delay": float("inf")}, None, "network.delay = inf: expected a finite number"),
    ({"delay": float("nan")}, None, "network.delay = nan: expected a finite number"),
    ({"delay": "fast"}, None, 'network.delay = "fast": expected a number'),
    ({"delay": True}, None, "network.delay = True: expected a number"),
    ({"jitter": -0.01}, None, "network.jitter = -0.01: expected a number >= 0"),
    ({"reorder_gap": -0.1}, None, "network.reorder_gap = -0.1: expected a number >= 0"),
    ({"loss": 1.5}, None, "network.loss = 1.5: expected a probability in [0, 1]"),
    ({"loss": -0.1}, None, "network.loss = -0.1: expected a probability in [0, 1]"),
    ({"duplicate": 2}, None, "network.duplicate = 2: expected a probability in [0, 1]"),
    ({"reorder": -1}, None, "network.reorder = -1: expected a probability in [0, 1]"),
    ({"jitter_dist": "gauss"}, None, 'network.jitter_dist = "gauss": expected one of'),
    ({"jitter_dist": 3}, None, "network.jitter_dist = 3: expected one of"),
    ({"dealy": 0.1}, None, "network.dealy = 0.1: unknown key; expected one of"),
    ({"burst": 0.5}, None, "network.burst = 0.5: expected a table {p_enter, p_exit, loss}"),
    ({"burst": {"p_enter": 1.2}}, None, "network.burst.p_enter = 1.2: expected a probability"),
    ({"burst": {"p_exit": -0.1}}, None, "network.burst.p_exit = -0.1: expected a probability"),
    ({"burst": {"loss": 2}}, None, "network.burst.loss = 2: expected a probability"),
    ({"burst": {"p_entr": 0.1}}, None, "network.burst.p_entr = 0.1: unknown key"),
    ({"kinds": 3}, None, "network.kinds = 3: expected a table"),
    ({"kinds": {"pose": {"delay": 0.1}}}, None, "network.kinds.pose = {'delay': 0.1}: unknown"),
    ({"kinds": {"leader": 0.1}}, None, "network.kinds.leader = 0.1: expected a table"),
    ({"kinds": {"leader": {"loss": 3}}}, None, "network.kinds.leader.loss = 3: expected a"),
    ({"kinds": {"leader": {"kinds": {}}}}, None, "network.kinds.leader.kinds = {}: unknown key"),
    ({"robots": 3}, None, "network.robots = 3: expected a table"),
    ({"robots": {"x": {}}}, None, 'network.robots.x: robot id "x" is not valid'),
    ({"robots": {"-1": {}}}, None, 'network.robots.-1: robot id "-1" is not valid'),
    ({"robots": {"03": {}}}, None, 'network.robots.03: robot id "03" is not valid'),
    ({"robots": {-2: {}}}, None, "network.robots.-2: robot id -2 is negative"),
    ({"robots": {"3": {}, 3: {}}}, None, "network.robots.3: robot 3 is given twice"),
    ({"robots": {"4": {}}}, 4, 'network.robots.4: robot id "4" is out of range; expected 0..3'),
    ({"robots": {"3": 0.5}}, None, "network.robots.3 = 0.5: expected a table"),
    ({"robots": {"3": {"loss": 1.1}}}, None, "network.robots.3.loss = 1.1: expected a"),
    ({"robots": {"3": {"from": 1}}}, None, "network.robots.3.from = 1: unknown key"),
    (
        {"robots": {"3": {"kinds": {"leader": {"delay": -2}}}}},
        None,
        "network.robots.3.kinds.leader.delay = -2: expected a number >= 0",
    ),
    (
        {"robots": {"3": {"kinds": {"odom": {}}}}},
        None,
        "network.robots.3.kinds.odom = {}: unknown message kind",
    ),
    ({"links": {"from": 1}}, None, "network.links = {'from': 1}: expected an array of tables"),
    ({"links": [5]}, None, "network.links[0] = 5: expected a table"),
    ({"links": [{"to": 1}]}, None, "network.links[0].from is missing: expected a robot id"),
    ({"links": [{"from": 1}]}, None, "network.links[0].to is missing: expected a robot id"),
    ({"links": [{"from": -1, "to": 2}]}, None, "network.links[0].from = -1: expected a robot id"),
    ({"links": [{"from": "2", "to": 1}]}, None, 'network.links[0].from = "2": expected a robot'),
    ({"links": [{"from": 1, "to": 9}]}, 4, "network.links[0].to = 9: expected a robot id in 0..3"),
    (
        {"links": [{"from": 1, "to": 1}]},
        None,
        "network.links[0].to = 1: expected a robot other than from = 1",
    ),
    (
        {"links": [{"from": 1, "to": 2}, {"from": 1, "to": 2, "loss": 0.5}]},
        None,
        "network.links[1].to = 2: expected a link not already given (from 1 in network.links[0])",
    ),
    ({"links": [{"from": 1, "to": 2, "loss": 7}]}, None, "network.links[0].loss = 7: expected"),
    ({"links": [{"from": 1, "to": 2, "kinds": {}}]}, None, "network.links[0].kinds = {}: unknown"),
]


@pytest.mark.parametrize(("raw", "n_robots", "message"), BAD, ids=[m for _, _, m in BAD])
def test_validation_errors_name_key_and_quote_value(
    raw: dict[str, Any], n_robots: int | None, message: str
) -> None:
    with pytest.raises(ScenarioError) as exc:
        parse_network(raw, n_robots=n_robots)
    assert str(exc.value).startswith(message)


def test_network_not_a_table() -> None:
    with pytest.raises(ScenarioError, match=r"^network = 5: expected a table"):
        parse_network(5)  # type: ignore[arg-type]


def test_scenario_section_and_set_overrides() -> None:
    raw = small_raw(n=4)
    raw["network"] = {"delay": 0.05, "robots": {"3": {"loss": 0.2}}}
    sc = parse_scenario(apply_overrides(raw, ["network.robots.3.loss=0.5", "network.jitter=0.01"]))
    cfg = sc.network
    assert cfg.params("leader", 3, None) == LinkParams(delay=0.05, jitter=0.01, loss=0.5)
    # a scenario is rejected when it is read, not later in a running process
    with pytest.raises(ScenarioError, match=r"^network\.delay = -1: expected a number >= 0"):
        parse_scenario(apply_overrides(raw, ["network.delay=-1"]))
    with pytest.raises(
        ScenarioError, match=r"^network\.robots\.4: .* out of range; expected 0\.\.3"
    ):
        parse_scenario(apply_overrides(raw, ["network.robots.4.loss=0.5"]))


# --- resolution ------------------------------------------------------------------------


def test_resolution_order() -> None:
    cfg = parse_network(
        {
            "loss": 0.1,
            "delay": 0.01,
            "burst": {"p_enter": 0.2, "p_exit": 0.4},
            "kinds": {"neighbour_pose": {"loss": 0.2, "jitter": 0.03}, "leader": {"delay": 0.5}},
            "robots": {
                "3": {
                    "loss": 0.3,
                    "burst": {"p_exit": 0.9},
                    "kinds": {"neighbour_pose": {"loss": 0.4, "duplicate": 0.1}},
                }
            },
            "links": [{"from": 2, "to": 3, "loss": 0.5, "delay": 0.02}],
        }
    )
    np_ = "neighbour_pose"
    assert cfg.params(np_, 3, 2).loss == 0.5  # link
    assert cfg.params(np_, 3, 1).loss == 0.4  # robot's kind
    assert cfg.params("leader", 3, None).loss == 0.3  # robot (all kinds) beats kinds.leader
    assert cfg.params("leader", 3, 2).loss == 0.3  # links are for neighbour_pose only
    assert cfg.params(np_, 4, 2).loss == 0.2  # kind
    assert cfg.params("own_pose", 4, None).loss == 0.1  # top level
    assert cfg.params("command", "world", 3).loss == 0.1  # the world: top level and kinds only
    assert cfg.params(np_, 2, 3).loss == 0.2  # the link is directed: 2 -> 3 only
    # single keys merge through the layers
    link = cfg.params(np_, 3, 2)
    assert (link.delay, link.jitter, link.duplicate) == (0.02, 0.03, 0.1)
    assert (link.burst_p_enter, link.burst_p_exit, link.burst_loss) == (0.2, 0.9, 1.0)
    assert cfg.params("leader", 4, None).delay == 0.5
    assert cfg.params("leader", 3, None).delay == 0.5  # robot 3 sets no delay
    assert cfg.params(np_, 3, 2) is cfg.params(np_, 3, 2)  # cached
    with pytest.raises(ValueError, match="unknown message kind"):
        cfg.params("odom", 0, None)


# --- statistics ------------------------------------------------------------------------


@pytest.mark.parametrize("dist", ["normal", "uniform", "exponential", "pareto"])
def test_fixed_delay_is_exact(dist: str) -> None:
    out = draw({"delay": 0.05, "jitter_dist": dist}, 2000)
    assert all(d == [0.05] for d in out)


def _copies(out: list[list[float]]) -> np.ndarray:
    return np.array([d for ds in out for d in ds])


def test_normal_jitter_mean_and_std() -> None:
    n, delay, jit = 20_000, 0.05, 0.01  # 5σ above 0: the clipping is negligible
    d = _copies(draw({"delay": delay, "jitter": jit}, n))
    assert len(d) == n
    assert abs(d.mean() - delay) < Z * jit / math.sqrt(n)
    assert abs(d.std() - jit) < Z * jit / math.sqrt(2 * n)


def test_normal_jitter_is_clipped_at_zero() -> None:
    n = 20_000
    d = _copies(draw({"delay": 0.0, "jitter": 0.01}, n))
    assert d.min() == 0.0
    assert abs(np.mean(d == 0.0) - 0.5) < binom_tol(0.5, n)


def test_uniform_jitter_bounds() -> None:
    n, delay, jit = 20_000, 0.05, 0.01
    d = _copies(draw({"delay": delay, "jitter": jit, "jitter_dist": "uniform"}, n))
    assert delay - jit <= d.min() < delay - jit + 0.001
    assert delay + jit - 0.001 < d.max() <= delay + jit
    sd = jit / math.sqrt(3)
    assert abs(d.mean() - delay) < Z * sd / math.sqrt(n)
    assert abs(d.std() - sd) < Z * sd / math.sqrt(2 * n)  # uniform's is smaller still


def test_exponential_jitter() -> None:
    n, delay, jit = 20_000, 0.05, 0.01
    d = _copies(draw({"delay": delay, "jitter": jit, "jitter_dist": "exponential"}, n))
    assert d.min() >= delay
    assert abs(d.mean() - (delay + jit)) < Z * jit / math.sqrt(n)
    # SE of the sample std for kurtosis 9: σ·sqrt((9 - 1) / 4n)
    assert abs(d.std() - jit) < Z * jit * math.sqrt(2.0 / n)


def test_pareto_jitter_mean_and_heavy_tail() -> None:
    n, delay, jit = 20_000, 0.05, 0.01
    d = _copies(draw({"delay": delay, "jitter": jit, "jitter_dist": "pareto"}, n))
    assert d.min() >= delay
    assert abs(d.mean() - (delay + jit)) < Z * math.sqrt(3.0) * jit / math.sqrt(n)
    # Lomax shape 3, scale 2·jitter: P(X > 5 jitter) = (1 + 2.5)^-3 ≈ 0.023 (exponential: 0.007)
    tail = (1.0 + 2.5) ** -3
    assert abs(np.mean(d - delay > 5 * jit) - tail) < binom_tol(tail, n)


@pytest.mark.parametrize("p", [0.1, 0.5])
def test_loss_rate(p: float) -> None:
    n = 20_000
    out = draw({"loss": p, "delay": 0.01}, n)
    assert abs(np.mean([d == [] for d in out]) - p) < binom_tol(p, n)
    assert all(d == [0.01] for d in out if d)


def test_loss_extremes() -> None:
    assert all(d == [] for d in draw({"loss": 1.0}, 500))
    assert all(len(d) == 1 for d in draw({"loss": 0.0, "jitter": 0.01}, 500))


def _runs(lost: np.ndarray) -> np.ndarray:
    """Lengths of the runs of consecutive True."""
    edges = np.diff(np.concatenate([[0], lost.astype(np.int8), [0]]))
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def test_gilbert_elliott_long_run_loss_and_burst_length() -> None:
    n, pe, px = 100_000, 0.05, 0.3
    out = draw({"burst": {"p_enter": pe, "p_exit": px, "loss": 1.0}}, n)
    lost = np.array([d == [] for d in out])
    pi = pe / (pe + px)
    lam = 1.0 - pe - px  # the chain's second eigenvalue: loss indicators are correlated
    se = math.sqrt(pi * (1 - pi) / n * (1 + lam) / (1 - lam))
    assert abs(lost.mean() - pi) < Z * se
    runs = _runs(lost)  # with good-state loss 0 and bad-state loss 1, runs = bad sojourns
    mean_len = 1.0 / px
    sd_len = math.sqrt(1.0 - px) / px  # geometric
    assert abs(runs.mean() - mean_len) < Z * sd_len / math.sqrt(len(runs))
    # independent loss at the same rate has much shorter runs: 1 / (1 - pi)
    assert runs.mean() > 2.5 / (1 - pi)


def test_gilbert_elliott_with_partial_loss_in_both_states() -> None:
    n, pe, px, bad, good = 100_000, 0.05, 0.3, 0.5, 0.02
    out = draw({"loss": good, "burst": {"p_enter": pe, "p_exit": px, "loss": bad}}, n)
    lost = np.array([d == [] for d in out])
    pi = pe / (pe + px)
    q = pi * bad + (1 - pi) * good
    lam = 1.0 - pe - px
    # Var(sum)/n = q(1-q) + 2 (bad - good)² π(1-π) λ / (1 - λ)
    var = q * (1 - q) + 2 * (bad - good) ** 2 * pi * (1 - pi) * lam / (1 - lam)
    assert abs(lost.mean() - q) < Z * math.sqrt(var / n)


def test_duplication_rate() -> None:
    n, loss, dup = 20_000, 0.1, 0.05
    out = draw({"loss": loss, "duplicate": dup, "delay": 0.02, "jitter": 0.005}, n)
    counts = np.array([len(d) for d in out])
    assert set(counts.tolist()) == {0, 1, 2}
    p2 = (1 - loss) * dup  # a lost message is not duplicated
    assert abs(np.mean(counts == 2) - p2) < binom_tol(p2, n)
    assert abs(np.mean(counts == 0) - loss) < binom_tol(loss, n)
    pairs = [d for d in out if len(d) == 2]
    assert np.mean([a != b for a, b in pairs]) == 1.0  # each copy has its own jitter


def _late_fraction(order: list[int]) -> float:
    """Fraction of messages delivered after a message sent later."""
    late, newest = 0, -1
    for k in order:
        if k < newest:
            late += 1
        newest = max(newest, k)
    return late / len(order)


def test_reorder_produces_out_of_order_deliveries_realtime() -> None:
    n, dt, r = 20_000, 0.01, 0.2
    raw = {"delay": 0.05, "reorder": r, "reorder_gap": 0.015}
    imp = Impairment(parse_network(raw), 3, 0)
    q: DelayQueue[int] = DelayQueue()
    order: list[int] = []
    for k in range(n):
        now = k * dt
        q.push(k, now, imp.deliveries("neighbour_pose", 1))
        order += q.pop_due(now)
    order += q.pop_due(math.inf)
    assert sorted(order) == list(range(n))
    # a message is late iff it is reordered (arrives 1.5 steps late) and the next one is not
    p = r * (1 - r)
    assert abs(_late_fraction(order) - p) < binom_tol(p, n)


def test_reorder_in_lockstep_and_no_reorder_keeps_order() -> None:
    n, dt, r = 20_000, 0.01, 0.2
    for reorder, expected in ((r, r * (1 - r)), (0.0, 0.0)):
        raw = {"delay": 0.05, "reorder": reorder, "reorder_gap": 0.015}
        imp = Impairment(parse_network(raw), 3, 0)
        q: DelayQueue[int] = DelayQueue()
        order: list[int] = []
        for k in range(n):
            steps = imp.deliveries_steps("neighbour_pose", 1, dt)
            assert steps in ([5], [7])  # 0.05 s and 0.065 s, rounded up
            q.push(k, k, steps)
            order += q.pop_due(k)
        order += q.pop_due(n + 100)
        assert sorted(order) == list(range(n))
        assert abs(_late_fraction(order) - expected) <= binom_tol(expected, n)


# --- determinism -----------------------------------------------------------------------

FULL = {
    "delay": 0.03,
    "jitter": 0.01,
    "loss": 0.1,
    "burst": {"p_enter": 0.05, "p_exit": 0.3},
    "duplicate": 0.05,
    "reorder": 0.1,
}


def _interleaved(imp: Impairment, n: int) -> list[list[float]]:
    out = []
    for k in range(n):
        out.append(imp.deliveries("neighbour_pose", 1 + k % 3))
        if k % 5 == 0:
            out.append(imp.deliveries("leader", None))
    return out


def test_same_seed_same_sequence_different_seed_or_receiver_different() -> None:
    cfg = parse_network(FULL)
    a = _interleaved(Impairment(cfg, 11, 2), 3000)
    assert a == _interleaved(Impairment(cfg, 11, 2), 3000)
    assert a != _interleaved(Impairment(cfg, 12, 2), 3000)
    assert a != _interleaved(Impairment(cfg, 11, 3), 3000)
    assert a != _interleaved(Impairment(cfg, 11, "world"), 3000)


def test_streams_are_independent() -> None:
    cfg = parse_network(FULL)
    alone = Impairment(cfg, 5, 0)
    b_alone = [alone.deliveries("neighbour_pose", 2) for _ in range(2000)]
    mixed = Impairment(cfg, 5, 0)
    b_mixed = []
    for k in range(2000):
        for _ in range(k % 4):  # an irregular amount of traffic on other streams
            mixed.deliveries("neighbour_pose", 1)
            mixed.deliveries("neighbour_pose", 3)
            mixed.deliveries("own_pose", None)
        b_mixed.append(mixed.deliveries("neighbour_pose", 2))
    assert b_mixed == b_alone
    # a stream first used late starts where a fresh one starts
    fresh = Impairment(cfg, 5, 0)
    assert alone.deliveries("neighbour_pose", 1) == fresh.deliveries("neighbour_pose", 1)


def test_overriding_another_stream_leaves_this_one_alone() -> None:
    base = _interleaved(Impairment(parse_network(FULL), 9, 0), 1000)
    other = {**FULL, "links": [{"from": 7, "to": 0, "loss": 1.0}], "kinds": {"command": {}}}
    assert _interleaved(Impairment(parse_network(other), 9, 0), 1000) == base


def test_common_random_numbers_more_loss_loses_a_superset() -> None:
    lo = draw({"loss": 0.1, "jitter": 0.01, "duplicate": 0.1}, 5000)
    hi = draw({"loss": 0.3, "jitter": 0.01, "duplicate": 0.1}, 5000)
    lost_lo = {k for k, d in enumerate(lo) if not d}
    lost_hi = {k for k, d in enumerate(hi) if not d}
    assert lost_lo < lost_hi
    assert all(lo[k] == hi[k] for k in range(5000) if k not in lost_hi)
    uni = draw({"loss": 0.1, "jitter": 0.01, "duplicate": 0.1, "jitter_dist": "uniform"}, 5000)
    assert [len(d) for d in uni] == [len(d) for d in lo]


# --- lockstep --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("delay", "dt", "steps"),
    [
        (0.0, 0.01, 0),
        (1e-7, 0.01, 1),
        (0.01, 0.01, 1),
        (0.03, 0.01, 3),  # 0.03 / 0.01 = 2.9999999999999996
        (0.05, 0.01, 5),  # 0.05 / 0.01 = 5.000000000000001
        (0.051, 0.01, 6),
        (0.1, 0.01, 10),
        (0.7, 0.1, 7),
        (0.25, 0.1, 3),
    ],
)
def test_lockstep_rounds_up_to_whole_steps(delay: float, dt: float, steps: int) -> None:
    imp = Impairment(parse_network({"delay": delay}), 0, 0)
    assert imp.deliveries_steps("leader", None, dt) == [steps]


def test_lockstep_is_seeded_like_realtime() -> None:
    cfg = parse_network(FULL)
    a, b = Impairment(cfg, 4, 1), Impairment(cfg, 4, 1)
    for _ in range(3000):
        d = a.deliveries("neighbour_pose", 0)
        s = b.deliveries_steps("neighbour_pose", 0, 0.01)
        assert s == [math.ceil(x / 0.01 - 1e-9) for x in d]
    with pytest.raises(ValueError, match="dt"):
        a.deliveries_steps("leader", None, 0.0)


def test_a_lockstep_step_gets_its_own_numbers_whoever_came_before() -> None:
    """Indexed by step, a message's fate does not depend on which earlier
    messages this receiver heard (spatial interest routes a neighbour's poses
    only while it is near), Gilbert–Elliott state included; in arrival order
    it does."""
    cfg = parse_network(
        {"delay": 0.03, "jitter": 0.02, "jitter_dist": "uniform", "loss": 0.1,
         "duplicate": 0.1, "reorder": 0.2, "burst": {"p_enter": 0.1, "p_exit": 0.3}}
    )  # fmt: skip
    every = Impairment(cfg, 5, 2)
    full = [every.deliveries_steps("neighbour_pose", 4, 0.01, k) for k in range(2000)]
    heard = [k for k in range(2000) if (k // 37) % 3 != 1]  # gaps of 37 steps and more
    some = Impairment(cfg, 5, 2)
    assert [some.deliveries_steps("neighbour_pose", 4, 0.01, k) for k in heard] == [
        full[k] for k in heard
    ]
    in_order = Impairment(cfg, 5, 2)
    assert [in_order.deliveries_steps("neighbour_pose", 4, 0.01) for _ in heard] != [
        full[k] for k in heard
    ]
    # with every message there, step order and arrival order are the same draws
    seq = Impairment(cfg, 5, 2)
    assert [seq.deliveries_steps("neighbour_pose", 4, 0.01) for _ in range(2000)] == full


def test_max_hold_bounds_every_delay() -> None:
    p = parse_network({"delay": 0.05, "jitter": 0.02, "jitter_dist": "uniform", "reorder": 0.3})
    hold = p.max_hold("neighbour_pose")
    assert hold == pytest.approx(0.05 + 0.02 + 0.02)
    imp = Impairment(p, 1, 0)
    delays = [d for _ in range(5000) for d in imp.deliveries("neighbour_pose", 3)]
    assert max(delays) <= hold and max(delays) > hold - 0.005
    for dist in ("normal", "exponential", "pareto"):  # no bound
        assert parse_network({"jitter": 0.01, "jitter_dist": dist}).max_hold("leader") == math.inf
    links = parse_network({"links": [{"from": 1, "to": 2, "delay": 0.3}]})
    assert links.max_hold("neighbour_pose") == 0.3 and links.max_hold("leader") == 0.0


# --- perfect networks ------------------------------------------------------------------


@pytest.mark.parametrize(
    "raw",
    [None, {}, {"delay": 0, "loss": 0.0, "reorder": 0.5, "reorder_gap": 0.0, "burst": {}}],
)
def test_perfect_config_delivers_everything_at_once(raw: dict[str, Any] | None) -> None:
    cfg = parse_network(raw)
    assert cfg.is_perfect
    for receiver in (0, 3, "world"):
        imp = Impairment(cfg, 1, receiver)
        assert imp.is_perfect
        for kind in KINDS:
            for sender in (None, 0, 2):
                assert all(imp.deliveries(kind, sender) == [0.0] for _ in range(50))
                assert imp.deliveries_steps(kind, sender, 0.01) == [0]


def test_is_perfect_per_receiver() -> None:
    cfg = parse_network(
        {"robots": {"3": {"loss": 0.5}}, "links": [{"from": 2, "to": 5, "delay": 1}]}
    )
    assert not cfg.is_perfect
    assert not Impairment(cfg, 0, 3).is_perfect
    assert not Impairment(cfg, 0, 5).is_perfect
    assert Impairment(cfg, 0, 2).is_perfect
    assert Impairment(cfg, 0, "world").is_perfect
    restored = parse_network({"loss": 0.1, "robots": {"3": {"loss": 0}}})
    assert Impairment(restored, 0, 3).is_perfect
    assert not Impairment(restored, 0, 4).is_perfect
    assert not parse_network({"burst": {"p_enter": 0.1}}).is_perfect
    assert parse_network({"burst": {"p_enter": 0.1, "loss": 0.0}}).is_perfect


# --- the queue -------------------------------------------------------------------------


def test_delay_queue_basics() -> None:
    q: DelayQueue[str] = DelayQueue()
    assert len(q) == 0 and q.next_due() is None and q.pop_due(1e9) == []
    q.push("a", 1.0, [0.5])
    q.push("b", 1.0, [0.2, 0.5])  # duplicated; its second copy ties with "a": arrival order
    q.push("lost", 1.0, [])
    q.push("c", 1.1, [0.0])
    assert len(q) == 4 and q.next_due() == 1.1
    assert q.pop_due(1.0) == []
    assert q.pop_due(1.2) == ["c", "b"]
    assert q.next_due() == 1.5
    assert q.pop_due(1.5) == ["a", "b"]
    assert len(q) == 0
    with pytest.raises(ValueError, match="delay"):
        q.push("x", 0.0, [-0.1])
    with pytest.raises(ValueError, match="delay"):
        q.push("x", 0.0, [math.nan])


_delays = st.lists(st.integers(0, 6), max_size=3)
_ops = st.lists(
    st.tuples(st.booleans(), st.integers(0, 3), _delays),  # (push?, time advance, delays)
    max_size=60,
)


def _check_queue(ops: list[tuple[bool, Any, list[Any]]]) -> None:
    q: DelayQueue[int] = DelayQueue()
    model: list[tuple[Any, int, int]] = []  # (due, seq, item), the reference
    seq, now, last_due, popped = 0, 0, None, []
    for item, (push, advance, delays) in enumerate(ops):
        now = now + advance
        if push:
            q.push(item, now, delays)
            for d in delays:
                model.append((now + d, seq, item))
                seq += 1
        else:
            got = q.pop_due(now)
            due = sorted(e for e in model if e[0] <= now)
            model = [e for e in model if e[0] > now]
            assert got == [e[2] for e in due]  # ties by arrival order
            for e in due:
                assert last_due is None or e[0] >= last_due  # non-decreasing delivery time
                last_due = e[0]
            popped += got
            nxt = q.next_due()
            assert nxt is None or nxt > now
        assert len(q) == len(model)
    popped += q.pop_due(math.inf)
    pushed = sorted(item for item, (push, _, delays) in enumerate(ops) if push for _ in delays)
    assert sorted(popped) == pushed  # everything exactly once
    assert len(q) == 0


@settings(max_examples=150, deadline=None)
@given(_ops)
def test_delay_queue_property_int_steps(ops: list[tuple[bool, int, list[int]]]) -> None:
    _check_queue(ops)


_fops = st.lists(
    st.tuples(
        st.booleans(),
        st.floats(0.0, 0.05, allow_nan=False),
        st.lists(st.floats(0.0, 0.2, allow_nan=False), max_size=3),
    ),
    max_size=60,
)


@settings(max_examples=150, deadline=None)
@given(_fops)
def test_delay_queue_property_float_times(ops: list[tuple[bool, float, list[float]]]) -> None:
    _check_queue(ops)


def test_impairment_rejects_bad_arguments() -> None:
    cfg = parse_network({"loss": 0.1})
    with pytest.raises(ValueError, match="seed"):
        Impairment(cfg, -1, 0)
    with pytest.raises(ValueError, match="receiver"):
        Impairment(cfg, 0, -3)
    with pytest.raises(ValueError, match="unknown message kind"):
        Impairment(cfg, 0, 0).deliveries("odom", None)
