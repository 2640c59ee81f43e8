"""zenform.nodes.node: the Histogram of latencies and the Inbox."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from zenform.nodes.inbox import Inbox
from zenform.outputs.histogram import Histogram
from zenform.transport.wire import DropCounter


def test_histogram_quantiles_within_one_percent_across_flushes() -> None:
    rng = np.random.default_rng(7)
    x = rng.lognormal(mean=math.log(5e-3), sigma=1.0, size=3 * Histogram.FLUSH + 17)
    h = Histogram()
    for v in x:
        h.add(float(v))
    assert h.count == x.size
    assert h.max == float(x.max())
    for q in (0.5, 0.9, 0.99):
        want = float(np.quantile(x, q, method="inverted_cdf"))
        got = h.quantile(q)
        assert got is not None and abs(got - want) <= 0.0101 * want, (q, got, want)


@settings(max_examples=200, deadline=None, database=None)
@given(
    st.lists(
        st.one_of(
            st.floats(min_value=-1.0, max_value=2e3),
            st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e-7, 1e-6]),
            # a forged stamp's age: 1e308 once overflowed the bin index (IndexError)
            st.sampled_from([1e12, -1e12, 1e305, 1.7e308, -1.7e308]),
        ),
        max_size=50,
    )
)
def test_histogram_ignores_non_finite_and_counts_negatives_as_zero(values: list[float]) -> None:
    """...and values beyond its top (1000 s) in its top bin, whatever their size."""
    h = Histogram()
    for v in values:
        h.add(v)
    finite = [max(v, 0.0) for v in values if math.isfinite(v)]
    assert h.count == len(finite)
    assert h.max == (max(finite) if finite else 0.0)
    assert int(h.counts.sum()) == len(finite)
    s = h.summary()
    if finite:
        assert s["p50"] is not None and 0.0 <= s["p50"] <= 1e3 * max(finite) + 1e-12
    else:
        assert s == {"p50": None, "p99": None, "max": None, "count": 0}


def test_histogram_reads_flush_what_was_added_since() -> None:
    h = Histogram()
    h.add(0.010)
    assert h.count == 1 and h.quantile(0.5) == 0.010  # capped by the exact max
    h.add(0.020)
    assert h.count == 2 and h.max == 0.020


def test_inbox_wakes_a_waiter_after_every_drain() -> None:
    inbox = Inbox(clock=lambda: 1.0)
    inbox.put("a", "k", 1)
    inbox.put("a", "k", 2)  # the event is set already: not set again
    assert [p for _, _, p, _ in inbox.drain()] == [1, 2]
    woke = threading.Event()

    def waiter() -> None:
        inbox.wait(5.0)
        woke.set()

    t = threading.Thread(target=waiter)
    t.start()
    inbox.put("a", "k", 3)  # after a drain: must wake the waiter
    assert woke.wait(5.0)
    t.join(5.0)
    assert [(k, p, at) for k, _, p, at in inbox.drain()] == [("a", 3, 1.0)]


def test_a_flooded_inbox_keeps_the_newest_counts_the_rest_and_drains_by_the_budget() -> None:
    drops = DropCounter()
    inbox = Inbox(clock=lambda: 1.0, limit=5, drops=drops)
    for n in range(8):
        inbox.put("a", "k", n)
    assert drops["inbox_full"] == 3 and len(inbox) == 5  # 0, 1, 2 pushed out unread
    assert [p for _, _, p, _ in inbox.drain(budget=2)] == [3, 4]
    t0 = time.monotonic()
    inbox.wait(5.0)  # what is left: the node's loop polls again at once
    assert time.monotonic() - t0 < 2.5
    assert [p for _, _, p, _ in inbox.drain()] == [5, 6, 7]
    assert drops.total == 3
