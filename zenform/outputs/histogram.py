"""A constant-memory latency histogram, read as percentiles."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np


class Histogram:
    """Log-spaced histogram of durations (s), 1 % resolution, 1 µs–1000 s.

    Constant memory whatever the run length; percentiles are read off the
    bin edges (within 1 %). Negative values count as 0, values beyond HI in
    its top bin (their index is taken of HI: 1e308 overflowed it), and the max
    is the largest value added; non-finite ones are ignored. `add` only
    appends to a buffer (it runs for every neighbour at every control tick);
    the buffer is binned with numpy every FLUSH values and before any read.
    """

    LO, HI, RATIO = 1e-6, 1e3, 1.01
    FLUSH = 4096

    def __init__(self) -> None:
        self.n_bins = math.ceil(math.log(self.HI / self.LO) / math.log(self.RATIO)) + 2
        self.counts = np.zeros(self.n_bins, dtype=np.int64)
        self._count = 0
        self._max = 0.0
        self._buf: list[float] = []

    def add(self, x: float) -> None:
        self._buf.append(x)
        if len(self._buf) >= self.FLUSH:
            self._flush()

    def _flush(self) -> None:
        if not self._buf:
            return
        x = np.asarray(self._buf, dtype=np.float64)
        self._buf = []
        x = np.maximum(x[np.isfinite(x)], 0.0)
        if not x.size:
            return
        self._count += int(x.size)
        self._max = max(self._max, float(x.max()))
        x = np.minimum(x, self.HI)  # beyond: the top bin (an index of 1e308 overflows)
        b = np.zeros(x.size, dtype=np.int64)
        up = x > self.LO
        b[up] = 1 + (np.log(x[up] / self.LO) / math.log(self.RATIO)).astype(np.int64)
        np.add.at(self.counts, np.minimum(b, self.n_bins - 1), 1)

    @property
    def count(self) -> int:
        self._flush()
        return self._count

    @property
    def max(self) -> float:
        self._flush()
        return self._max

    def quantile(self, q: float) -> float | None:
        if self.count == 0:
            return None
        b = int(np.searchsorted(np.cumsum(self.counts), q * self.count, side="left"))
        if b == 0:
            return min(self.max, self.LO)
        return min(self.max, self.LO * self.RATIO**b)

    def summary(self, scale: float = 1e3) -> dict[str, float | int | None]:
        """p50/p99/max (default in ms) and the sample count."""
        q = [self.quantile(p) for p in (0.5, 0.99)]
        return {
            "p50": None if q[0] is None else q[0] * scale,
            "p99": None if q[1] is None else q[1] * scale,
            "max": self.max * scale if self.count else None,
            "count": self.count,
        }

    def bins(self, scale: float = 1e3, unit: str = "ms") -> dict[str, Any]:
        """The non-empty bins, compactly: {"unit", "lo", "ratio", "index", "count"}.

        Bin 0 holds [0, lo], bin b >= 1 holds [lo·ratio^(b−1), lo·ratio^b) (the
        last one also everything above HI); lo = LO·scale in `unit`.
        `bin_edges` turns it back into edges and counts.
        """
        self._flush()
        idx = np.flatnonzero(self.counts)
        return {
            "unit": unit,
            "lo": self.LO * scale,
            "ratio": self.RATIO,
            "index": idx.tolist(),
            "count": self.counts[idx].tolist(),
        }


def bin_edges(bins: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lower, upper, count) arrays of the bins `Histogram.bins` wrote, in its unit.

    A malformed entry raises ValueError naming what was expected.
    """
    try:
        lo, ratio = float(bins["lo"]), float(bins["ratio"])
        idx = np.asarray(bins["index"], dtype=np.int64)
        count = np.asarray(bins["count"], dtype=np.int64)
    except (KeyError, TypeError, ValueError) as exc:
        what = str(bins)[:80]
        raise ValueError(f"histogram bins {what}: expected lo, ratio, index, count") from exc
    if idx.shape != count.shape or idx.ndim != 1 or (idx < 0).any() or not lo > 0 or not ratio > 1:
        raise ValueError(f"histogram bins {str(bins)[:80]}: expected lo > 0, ratio > 1, index >= 0")
    upper = lo * ratio ** idx.astype(np.float64)
    lower = np.where(idx == 0, 0.0, upper / ratio)
    return lower, upper, count
