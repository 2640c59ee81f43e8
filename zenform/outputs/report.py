"""The paper's Fig. 9, panels (a)–(k), rendered from a recorded run into one PNG.

Everything is drawn on a `matplotlib.figure.Figure` with the Agg canvas (canvas.py), never
through pyplot's global state, so a report can be written from any process or
thread (a launcher, a test worker) without a display.

Layout (4 rows × 3 columns, row-major as in the paper): a b c / d e f /
g h i / j k and a text cell with the scenario and the run's metrics. A
distributed run (its latency.json given) adds a fifth row: l) sense→act
latency, m) pose ages (on worldsim's clock; in lockstep, simulation time) and their figures,
and a sixth: n), o) both over the run's time.
"""

from __future__ import annotations

import math
from collections.abc import Container, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch
from matplotlib.ticker import FuncFormatter, LogFormatter

from zenform.config.scenario import Scenario
from zenform.law.kinematics import FloatArray, wrap_angle
from zenform.law.simulate import Trajectory
from zenform.outputs.canvas import Canvas
from zenform.outputs.metrics import BLOCK, robot_distances
from zenform.outputs.palette import robot_rgb
from zenform.outputs.png import save_png

FIGSIZE = (18.0, 20.0)  # inches
DPI = 90  # → 1620 × 1800 pixels
# Plotted points per line at most: a panel is ~470 pixels wide, and a min–max
# envelope of 500 buckets (one per pixel column or so) draws the same picture as
# every sample while costing a fraction of the drawing time.
MAX_POINTS = 1000
# Fixed margins (fractions of the figure): matplotlib's constrained layout
# measured every tick label twice, most of the report's time.
GRID = {"left": 0.045, "right": 0.985, "top": 0.935, "bottom": 0.03, "wspace": 0.2, "hspace": 0.28}

PANEL_TITLES = (
    "a) Locations of robots in XY-plane",
    "b) x coordinates as a function of time",
    "c) y coordinates as a function of time",
    "d) Robot orientation as a function of time",
    "e) Error in x coordinates as a function of time",
    "f) Error in y coordinates as a function of time",
    "g) Orientation error as a function of time",
    "h) Linear velocity control",
    "i) Angular velocity control",
    "j) 'Freeze' signal",
    "k) Distances between robots",
)

LATENCY_TITLES = (
    "l) Sense→act latency (worldsim's clock)",
    "m) Pose age of the oldest neighbour (on worldsim's clock)",
)
# the sixth row: both over the run (latency.json's over_time)
OVER_TIME_TITLES = (
    "n) Sense→act latency over time",
    "o) Pose age of the oldest neighbour over time",
)
LATENCY_ROWS = 6  # a distributed run's report: the paper's 4, distributions, over time
# panel m of a lockstep run: its delays are whole steps of simulation time, and
# its wall clock says only how fast the run went (latency.json's pose_age_sim_ms)
LOCKSTEP_AGE_TITLE = "m) Pose age of the oldest neighbour (simulation time)"


@dataclass(frozen=True)
class _AgeView:
    """How panel m and the info box show pose ages: latency.json's keys, and words."""

    title: str
    bins: str  # the distribution's key
    xlabel: str
    p99: str  # the key of the agents' largest p99
    unit: str
    about: tuple[str, ...]


_WALL_AGES = _AgeView(
    LATENCY_TITLES[1],
    "pose_age_ms",
    "ms (on worldsim's clock)",
    "pose_age_ms_p99_max_over_agents",
    "ms",
    (
        "Pose ages: an agent's wall clock minus the sender's",
        "stamp, both corrected to worldsim's clock by offsets",
        "measured at the start (latency.json agents.<i>.clock).",
    ),
)
_SIM_AGES = _AgeView(
    LOCKSTEP_AGE_TITLE,
    "pose_age_sim_ms",
    "ms of simulation time",
    "pose_age_sim_ms_p99_max_over_agents",
    "ms of sim time",
    (
        "Pose ages: the agent's step time minus the pose's",
        "stamp, in simulation time (an injected delay shows",
        "here; wall-clock ages: latency.json pose_age_ms).",
    ),
)

INFO_LABEL = "info"  # the label of the 12th (text) cell; the data axes carry none
LATENCY_INFO_LABEL = "latency info"
TICKS_AHEAD = 12  # major ticks per axis made with the frame (Report)
DIST_BINS = 60  # bars drawn per latency distribution at most

_LW = 0.8  # data line width (points)
_LW_REF = 0.6  # desired-signal line width


# --------------------------------------------------------------------------- decimation


def _stride(k: int, max_points: int = MAX_POINTS) -> np.ndarray:
    """Indices 0, s, 2s, … of k samples, at most ~max_points, always ending at k − 1."""
    if k == 0:
        return np.zeros(0, dtype=np.intp)
    s = max(1, math.ceil(k / max_points))
    idx = np.arange(0, k, s)
    if idx[-1] != k - 1:
        idx = np.append(idx, k - 1)
    return idx


def envelope(
    t: FloatArray, y: FloatArray, max_points: int = MAX_POINTS
) -> tuple[FloatArray, FloatArray]:
    """Min–max decimation of columns: (K,), (K, P) → (L, P) times and values, L ≤ max_points.

    Each bucket of samples is replaced by its minimum and its maximum in time
    order, so short spikes (velocity peaks near obstacles, brief freezes, the
    closest approach of two robots) survive, which a plain stride would miss.
    NaN samples are skipped; an all-NaN bucket plots as a gap.
    """
    k = y.shape[0]
    y = y.reshape(k, -1)
    if k <= max_points:
        return np.broadcast_to(t[:, None], (k, y.shape[1])), y
    return _bucket_extremes(t, y, _bucket(k, max_points))


def _bucket(k: int, max_points: int = MAX_POINTS) -> int:
    """Samples per bucket of envelope's decimation of k > max_points samples."""
    return math.ceil(k / max(1, max_points // 2))


def _bucket_extremes(t: FloatArray, y: FloatArray, b: int) -> tuple[FloatArray, FloatArray]:
    """envelope's (K,), (K, P) → (2 nb, P), buckets of b samples from the first
    (the last one short of b where K is not a multiple of b: padded with NaN)."""
    k, p = y.shape
    nb = math.ceil(k / b)
    pad = nb * b - k
    yp = np.concatenate([y, np.full((pad, p), np.nan)]) if pad else y
    tp = np.concatenate([t, np.full(pad, t[-1])]) if pad else t
    # column by column, each bucket's samples adjacent in memory: the reductions
    # run along it (3x faster; the pair distances come column-major already)
    blocks = np.ascontiguousarray(yp.T).reshape(p, nb, b)
    nan = np.isnan(blocks)
    if nan.any():
        imin = np.where(nan, np.inf, blocks).argmin(axis=2)
        imax = np.where(nan, -np.inf, blocks).argmax(axis=2)
    else:  # the usual case: no copies needed
        imin, imax = blocks.argmin(axis=2), blocks.argmax(axis=2)
    first = np.minimum(imin, imax).T
    second = np.maximum(imin, imax).T
    base = (np.arange(nb) * b)[:, None]
    idx = np.stack([first + base, second + base], axis=1).reshape(2 * nb, p)
    return tp[idx], np.take_along_axis(yp, idx, axis=0)


class PairDistances(NamedTuple):
    """What panel k draws of the robot pairs' distances (distance_envelope)."""

    t: FloatArray  # (L, P) envelope's times
    d: FloatArray  # (L, P) envelope's values
    pairs: int  # P
    closest: tuple[int, int, float] | None  # _first_min's (k, p) and d[k, p]; None: no number


def distance_envelope(
    t: FloatArray, pose: FloatArray, max_points: int = MAX_POINTS
) -> PairDistances:
    """envelope(t, robot_distances(pose)) and the closest approach, computed a
    block of whole buckets at a time: the same values, without the whole run's
    distances (21 MB for the paper, and some 60 MB more of temporaries, which a
    report worker pays for page by page: docs/performance.md, "the metrics in
    blocks")."""
    k = pose.shape[0]
    if k <= max_points:  # nothing decimated: one block
        d = robot_distances(pose)
        tt, dd = envelope(t, d, max_points)
        return PairDistances(tt, dd, d.shape[1], _closest(d, 0, None))
    b = _bucket(k, max_points)
    step = max(1, BLOCK // b) * b  # samples per block: whole buckets
    ts, ds = [], []
    closest: tuple[int, int, float] | None = None
    for a in range(0, k, step):
        d = robot_distances(pose[a : a + step])
        tt, dd = _bucket_extremes(t[a : a + step], d, b)
        ts.append(tt)
        ds.append(dd)
        closest = _closest(d, a, closest)
    return PairDistances(np.concatenate(ts), np.concatenate(ds), ds[0].shape[1], closest)


def _closest(
    d: FloatArray, a: int, before: tuple[int, int, float] | None
) -> tuple[int, int, float] | None:
    """The closest approach so far, given the (K, P) distances from sample a on:
    the first smallest in row-major order, NaN skipped (an earlier block's on a tie)."""
    if np.isnan(d).all():
        return before
    k, p = _first_min(d)
    if before is not None and not d[k, p] < before[2]:
        return before
    return a + k, p, float(d[k, p])


def _unwrap(a: FloatArray) -> FloatArray:
    """np.unwrap along axis 0, per column, over the finite samples only (NaN stays NaN)."""
    out = np.array(a, dtype=np.float64, copy=True)
    if np.isfinite(out).all():  # the usual case: all columns at once
        return _unwrap_finite(out)
    for j in range(out.shape[1]):
        ok = np.isfinite(out[:, j])
        if ok.any():
            out[ok, j] = np.unwrap(out[ok, j])
    return out


def _unwrap_finite(p: FloatArray) -> FloatArray:
    """np.unwrap(p, axis=0) of finite samples, its arithmetic only where it corrects.

    np.unwrap reduces every step modulo 2π and then keeps the correction only
    of steps of π or more: a few of the paper's 375,000; the rest add 0 to the
    same cumulative sum, so this is bit for bit np.unwrap's, in a third of its time.
    """
    dd = np.diff(p, axis=0)
    big = np.abs(dd) >= np.pi
    correct = np.zeros_like(dd)
    if big.any():
        d = dd[big]
        mod = np.mod(d + np.pi, 2 * np.pi) - np.pi
        mod[(mod == -np.pi) & (d > 0)] = np.pi
        correct[big] = mod - d
    up = p.copy()
    up[1:] = p[1:] + correct.cumsum(axis=0)
    return up


def _first_finite(a: FloatArray) -> FloatArray:
    """(P,) first finite value of each column of a (K, P) array (0 where none)."""
    ok = np.isfinite(a)
    k = ok.argmax(axis=0)
    v = a[k, np.arange(a.shape[1])]
    return np.where(ok.any(axis=0), v, 0.0)


def unwrapped_headings(theta: FloatArray, theta_ref: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(K, N) headings and their references unwrapped in time (rad).

    Each robot's unwrapped heading is shifted by a whole number of turns so it
    starts within π of its unwrapped reference: the two curves of panel (d)
    then differ by the orientation error rather than by an arbitrary 2π.
    """
    th = _unwrap(theta)
    ref = _unwrap(theta_ref)
    turns = np.round((_first_finite(ref) - _first_finite(th)) / (2.0 * np.pi))
    return th + 2.0 * np.pi * turns, ref


# --------------------------------------------------------------------------- helpers


def robot_colors(n: int) -> list[tuple[float, float, float]]:
    """One colour per robot (zenform.outputs.palette, as in the rerun recording)."""
    return [tuple(c / 255 for c in robot_rgb(i, n)) for i in range(n)]  # type: ignore[misc]


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


def summary_line(metrics: Mapping[str, Any]) -> str:
    """The one-line metrics summary of the suptitle."""
    parts = [f"collisions: {_fmt(metrics.get('collisions'))}"]
    d = metrics.get("min_robot_distance")
    parts.append(f"min robot distance: {_fmt(d)}{' m' if d is not None else ''}")
    s = metrics.get("settle_time_s")
    if metrics.get("settled", True) is False:
        parts.append("settle time: not settled")
    else:
        parts.append(f"settle time: {_fmt(s)} s" if s is not None else "settle time: —")
    return "   |   ".join(parts)


def _time_axes(ax: Axes, title: str, ylabel: str) -> None:
    ax.set_title(title, loc="left", fontsize=11)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.grid(True, lw=0.4, alpha=0.5)


def _plot_series(
    ax: Axes,
    t: FloatArray,
    y: FloatArray,
    colors: Sequence[Any],
    *,
    lw: float = _LW,
    ls: str = "-",
    alpha: float = 1.0,
    marker: str | None = None,
    drawstyle: str = "default",
) -> list[Line2D]:
    """One decimated line per column of y (K, N), column i in colors[i].

    The Line2D are made and added directly: what ax.plot makes of these
    arguments, without its argument parsing (a third of the report's build).
    """
    tt, yy = envelope(t, y)
    lines = []
    for i in range(yy.shape[1]):
        line = Line2D(
            tt[:, i],
            yy[:, i],
            color=colors[i % len(colors)],
            lw=lw,
            ls=ls,
            alpha=alpha,
            marker=marker,
            ms=4,
            drawstyle=drawstyle,
        )
        lines.append(ax.add_line(line))
    ax.autoscale_view()
    return lines


# --------------------------------------------------------------------------- panels


def _panel_xy_frame(ax: Axes, sc: Scenario) -> None:
    """Panel (a) before its data: obstacles, labels, legend (the scenario's alone)."""
    for c, r, big in zip(sc.obstacles, sc.obstacle_radius, sc.obstacle_range, strict=True):
        ax.add_patch(Circle(tuple(c), float(r), fc="0.35", ec="0.15", lw=0.6, zorder=3))
        ax.add_patch(Circle(tuple(c), float(big), fill=False, ec="0.35", ls="--", lw=0.7))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(PANEL_TITLES[0], loc="left", fontsize=11)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.4, alpha=0.5)
    handles = [
        Line2D([], [], color="k", ls="--", lw=1.0, label="virtual leader"),
        Line2D([], [], color="0.3", marker="o", mfc="none", ls="", label="start"),
        Line2D([], [], color="0.3", marker="o", ls="", label="end (arrow: heading)"),
        Line2D([], [], color="0.3", marker="x", ls="", label="final desired point"),
    ]
    if sc.n_obstacles:
        handles += [
            Patch(fc="0.35", ec="0.15", label="obstacle, radius r"),
            Patch(fill=False, ec="0.35", ls="--", label="APF range R"),
        ]
    ax.legend(handles=handles, loc="best", fontsize=7, framealpha=0.8)


def _panel_xy(ax: Axes, tr: Trajectory, sc: Scenario, colors: Sequence[Any]) -> None:
    """Panel (a)'s data: paths, start and end points, goals, headings.

    Every artist here has a z-order of its own kind (lines 2, points 4 and 5,
    arrows 6; the obstacles 1 and 3), so drawing them after the frame's
    obstacles gives the picture of one pass.
    """
    n = tr.pose.shape[1]
    idx = _stride(tr.t.shape[0])
    p = tr.pose[idx]
    for i in range(n):
        ax.plot(p[:, i, 0], p[:, i, 1], color=colors[i], lw=_LW, label=f"robot {i}")
    lead = tr.leader[idx]
    ax.plot(lead[:, 0], lead[:, 1], color="k", ls="--", lw=1.0, label="leader")
    start, end = tr.pose[0], tr.pose[-1]
    ax.scatter(start[:, 0], start[:, 1], s=28, facecolors="none", edgecolors=colors, zorder=4)
    ax.scatter(end[:, 0], end[:, 1], s=22, c=colors, zorder=5)
    goal = tr.desired[-1]
    ax.scatter(goal[:, 0], goal[:, 1], s=40, marker="x", c=colors, lw=1.0, zorder=5)
    # heading arrows at the final poses, sized to the plotted extent
    xy = np.concatenate([p[:, :, :2].reshape(-1, 2), lead[:, :2], sc.obstacles])
    xy = xy[np.isfinite(xy).all(axis=1)]
    extent = float(np.ptp(xy, axis=0).max()) if xy.size else 1.0
    arrow = 0.04 * max(extent, 1.0)
    ax.quiver(
        end[:, 0],
        end[:, 1],
        arrow * np.cos(end[:, 2]),
        arrow * np.sin(end[:, 2]),
        color=colors,
        angles="xy",
        scale_units="xy",
        scale=1.0,
        width=0.004,
        zorder=6,
    )


def _panel_distances(ax: Axes, tr: Trajectory, sc: Scenario) -> None:
    n = tr.pose.shape[1]
    r = float(sc.radius.max())
    big = float(sc.range.max())
    if n < 2:
        ax.text(0.5, 0.5, "no robot pairs (N = 1)", ha="center", va="center",
                transform=ax.transAxes, fontsize=12, color="0.4")  # fmt: skip
        ax.set_xlim(float(np.nanmin(tr.t)), float(np.nanmax(tr.t)) + 1e-9)
    else:
        tt, dd, pairs, closest = distance_envelope(tr.t, tr.pose)
        finite = dd[np.isfinite(dd)]
        top = max(3.0 * big, 2.5 * 2.0 * r)  # the part near 2r stays readable
        clipped = bool(finite.size) and float(finite.max()) > top
        note = f", y clipped at {top:.3g} m" if clipped else ""
        if finite.size:
            top = max(min(top, float(finite.max()) * 1.05), 2.0 * r * 1.5)
        # a pair never below the top (2/5 of the paper's 105) draws nothing: not drawn
        # (a pixel's margin kept for the line's width); one pair stays for the x limits
        low = np.where(np.isfinite(dd), dd, np.inf).min(axis=0)
        seen = low <= top * 1.01
        seen[np.argmin(low)] = True
        ax.plot(tt[:, seen], dd[:, seen], lw=0.4, alpha=0.6, color="tab:blue")
        ax.plot([], [], lw=0.4, color="tab:blue", label=f"{pairs} pairs{note}")
        if finite.size and closest is not None:
            ax.set_ylim(0.0, top)
            k, _, least = closest
            ax.plot([tr.t[k]], [least], "v", color="crimson", ms=6, zorder=5,
                    label=f"closest: {least:.3f} m at t = {tr.t[k]:.2f} s")  # fmt: skip
    ax.axhline(2.0 * r, color="crimson", ls="--", lw=1.0, label=f"2r = {2.0 * r:g} m")
    ax.axhline(r, color="crimson", ls=":", lw=1.0, label=f"r = {r:g} m")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.8)


def _first_min(d: FloatArray) -> tuple[int, int]:
    """(k, p) of the smallest value of a (K, P) array, NaN skipped, the first in
    row-major order: np.nanargmin's, without its copy of d (a fifth of panel k)."""
    cols = d.T  # (P, K), contiguous as robot_distances returns it
    hit = cols == np.nanmin(cols)
    ks = np.where(hit.any(axis=1), hit.argmax(axis=1), d.shape[0])
    p = int(np.argmin(ks))
    return int(ks[p]), p


def _panel_freeze_frame(ax: Axes, n: int) -> None:
    _time_axes(ax, PANEL_TITLES[9], "robot (lane raised = frozen)")
    ax.set_ylim(-0.4, n - 0.1)
    if n <= 20:
        ax.set_yticks(np.arange(n), [str(i) for i in range(n)], fontsize=7)


def _panel_freeze(ax: Axes, tr: Trajectory, colors: Sequence[Any]) -> None:
    n = tr.frozen.shape[1]
    lanes = np.arange(n)[None, :] + 0.7 * tr.frozen.astype(np.float64)
    marker = "o" if tr.t.shape[0] == 1 else None
    _plot_series(ax, tr.t, lanes, colors, lw=1.0, marker=marker, drawstyle="steps-post")
    frozen_any = np.flatnonzero(tr.frozen.any(axis=1))
    if frozen_any.size:
        ax.axvline(tr.t[frozen_any[-1]], color="0.4", ls=":", lw=0.8)


def _panel_info(ax: Axes, sc: Scenario, k: int, metrics: Mapping[str, Any] | None) -> None:
    c = sc.control
    lines = [
        f"scenario: {sc.name}",
        f"robots N = {sc.n_robots}, obstacles M = {sc.n_obstacles}",
        f"robot r = {float(sc.radius.max()):g} m, R = {float(sc.range.max()):g} m (max)",
        f"dt = {sc.dt:g} s, duration = {sc.duration:g} s, samples K = {k}",
        f"c1 = {c.c1:g}, c2 = {c.c2:g}, t_u = {c.t_u:g} s, v_t = {c.v_t:g} m/s",
    ]
    bounds = (("v_max", c.v_max, "m/s"), ("w_max", c.w_max, "rad/s"))
    limits = [f"{name} = {v:g} {unit}" for name, v, unit in bounds if math.isfinite(v)]
    if limits:  # not the paper's law: say so where the figures are read
        lines.append("limited: " + ", ".join(limits))
    if metrics:
        lines += ["", "metrics:"]
        # the figures only: a table (lost_per_link) is no line of the list
        flat = {k: v for k, v in metrics.items() if not isinstance(v, Mapping)}
        width = max((len(str(k)) for k in flat), default=0)
        lines += [f"  {k:<{width}}  {_fmt(v)}" for k, v in flat.items()]
    ax.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", family="monospace", fontsize=9,
            transform=ax.transAxes,
            bbox={"boxstyle": "round", "fc": "0.96", "ec": "0.7"})  # fmt: skip


def _panel_distribution(ax: Axes, title: str, bins: Any, xlabel: str) -> None:
    """A latency histogram (Histogram.bins) as a density over log-spaced bins."""
    from zenform.outputs.histogram import bin_edges

    ax.set_title(title, loc="left", fontsize=11)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("share of samples")
    ax.grid(True, lw=0.4, alpha=0.5)
    try:
        _, upper, count = bin_edges(bins) if bins else (None, None, None)
    except ValueError:
        upper = count = None
    if count is None or not count.sum():
        ax.text(0.5, 0.5, "no samples", ha="center", va="center", transform=ax.transAxes,
                fontsize=12, color="0.4")  # fmt: skip
        return
    ratio = float(bins["ratio"])
    cum = np.cumsum(count) / count.sum()
    at = [min(int(np.searchsorted(cum, q)), upper.size - 1) for q in (0.5, 0.99)]
    quantiles = [float(upper[k]) for k in at]
    # on screen, ~DIST_BINS wider bins over the samples' range: the 1 % ones are
    # finer than the panel's pixels (bin 0, [0, lo], drawn one bin below the next)
    first = np.log(upper[0]) / np.log(ratio)
    pos = np.round(np.log(upper) / np.log(ratio) - first).astype(np.int64)
    width = max(1, math.ceil((int(pos[-1]) + 1) / DIST_BINS))
    dense = np.bincount(pos // width, weights=count)
    edges = upper[0] / ratio * ratio ** (width * np.arange(dense.size + 1, dtype=np.float64))
    ax.stairs(dense / count.sum(), edges, fill=True, alpha=0.4, color="tab:blue")
    ax.set_xscale("log")
    lo, hi = float(edges[0]), float(edges[-1])
    if hi < 10.0 * lo:
        # a narrow distribution (a lockstep run's fixed delay is one bin) shown
        # within a decade, as a spike rather than a block filling the panel
        mid = math.sqrt(lo * hi)
        ax.set_xlim(mid / math.sqrt(10.0), mid * math.sqrt(10.0))
        centres = np.sqrt(edges[:-1] * edges[1:])
        ax.vlines(centres, 0.0, dense / count.sum(), color="tab:blue", lw=4, alpha=0.6)
    # ticks as plain numbers (2, 30, 1e−03): the default's 2×10⁰, 3×10⁰, ...
    # on a span of one or two decades (the usual latencies) overlapped
    ax.xaxis.set_major_formatter(LogFormatter(labelOnlyBase=False))
    ax.xaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False))
    for q, x, ls in zip((50, 99), quantiles, ("--", ":"), strict=True):
        ax.axvline(x, color="crimson", ls=ls, lw=1.0, label=f"p{q} ≤ {x:.3g}")
    ax.plot([], [], " ", label=f"{int(count.sum())} samples, max < {float(upper[-1]):.3g}")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.8)


def _panel_over_time(ax: Axes, title: str, lat: Mapping[str, Any], key: str, unit: str) -> None:
    """p50, p99 and max per bin of the run's time (latency.json over_time[key])."""
    over = lat.get("over_time") or {}
    series = over.get(key) or {}
    ax.set_title(title, loc="left", fontsize=11)
    ax.set_xlabel("t [s] (the run's time when worldsim received them)")
    ax.set_ylabel(unit)
    ax.grid(True, lw=0.4, alpha=0.5)
    try:
        t = np.asarray(series.get("t_s") or [], dtype=np.float64)
        ys = {q: np.asarray(series.get(q) or [], dtype=np.float64) for q in ("p50", "p99", "max")}
    except (TypeError, ValueError):
        t, ys = np.zeros(0), {}
    if not t.size or any(y.shape != t.shape for y in ys.values()):
        ax.text(0.5, 0.5, "no samples", ha="center", va="center", transform=ax.transAxes,
                fontsize=12, color="0.4")  # fmt: skip
        return
    width = float(over.get("bin_s") or 1.0)
    edges = np.append(t, t[-1] + width)  # each bin drawn over its width
    for q, color, lw in (("max", "0.6", 0.6), ("p99", "crimson", 1.0), ("p50", "tab:blue", 1.0)):
        y = ys[q]
        ax.stairs(y, edges, color=color, lw=lw, label=q, baseline=None)
    if np.all(ys["p50"] > 0.0):
        ax.set_yscale("log")  # spikes of hundreds of ms over a floor of a few
        plain = FuncFormatter(lambda v, _: f"{v:g}")  # 20, not 2×10¹
        ax.yaxis.set_major_formatter(plain)
        ax.yaxis.set_minor_formatter(plain)
    ax.legend(loc="best", fontsize=8, framealpha=0.8, title=f"per {width:g} s")


def _age_view(lat: Mapping[str, Any]) -> _AgeView:
    """Simulation-time ages for a lockstep run whose latency.json has them (those
    of earlier versions have only wall-clock ones, drawn as before)."""
    dist = lat.get("distributions")
    sim = lat.get("mode") == "lockstep" and isinstance(dist, Mapping) and _SIM_AGES.bins in dist
    if sim:
        return _SIM_AGES
    ages = dist.get(_WALL_AGES.bins) if isinstance(dist, Mapping) else None
    raw = ages.get("raw_agents") if isinstance(ages, Mapping) else None
    if not raw or not isinstance(raw, list):
        return _WALL_AGES
    # agents whose clock offsets were not measured: their ages are two clocks' raw difference
    ids = ", ".join(str(i) for i in raw[:8]) + (", …" if len(raw) > 8 else "")
    return replace(
        _WALL_AGES,
        xlabel=f"ms (worldsim's clock; raw for agents {ids})",
        about=(*_WALL_AGES.about[:2], f"measured at the start; raw for agents {ids}."),
    )


def _panel_latency_info(ax: Axes, lat: Mapping[str, Any]) -> None:
    ax.set_label(LATENCY_INFO_LABEL)
    ax.axis("off")
    view = _age_view(lat)
    age = f"pose age p99, max over agents [{view.unit}]: {_fmt(lat.get(view.p99))}"
    lines = [f"mode: {lat.get('mode')}, speed: {_fmt(lat.get('speed'))}", ""]
    for key, name in (("sense_act_ms", "sense→act [ms]"),):
        q = lat.get(key) or {}
        lines.append(f"{name}: p50 {_fmt(q.get('p50'))}, p99 {_fmt(q.get('p99'))}, "
                     f"max {_fmt(q.get('max'))}")  # fmt: skip
    lines += [
        age,
        f"missed deadlines: {_fmt(lat.get('missed_deadlines_total'))}",
        f"step timeouts: {_fmt(lat.get('step_timeouts'))}",
        f"in range, unheard: {_fmt(lat.get('in_range_unheard_total'))}",
        "",
        *view.about,
    ]
    # at the bottom of its cell: a long metrics list above may reach into the row
    ax.text(0.0, 0.0, "\n".join(lines), va="bottom", ha="left", family="monospace", fontsize=9,
            transform=ax.transAxes,
            bbox={"boxstyle": "round", "fc": "0.96", "ec": "0.7"})  # fmt: skip


def _suptitle(fig: Figure, sc: Scenario, n: int, metrics: Mapping[str, Any] | None) -> None:
    m = sc.n_obstacles
    text = (
        f"zenform — scenario '{sc.name}': {n} robot{'s' * (n != 1)}, {m} obstacle{'s' * (m != 1)}"
    )
    if metrics:
        text += "\n" + summary_line(metrics)
    fig.suptitle(text, fontsize=14)


class Report:
    """Fig. 9 built in three steps, each from what is known by then.

    `Report(sc)` makes the figure, its panels' titles, labels, grids, legends
    and the obstacles: the scenario's part, which a worker process builds
    while the run is still simulated. `add_trajectory(tr)` draws the data and
    `add_metrics(metrics, latency)` the suptitle, the text cell and the
    latency row. The artists are those of one pass in the same drawing order
    (the frame's lines come before the data only where they did so anyway).
    n: robots (the scenario's by default); rows: LATENCY_ROWS for the latency rows.
    """

    # the axes add_metrics draws into: the text cell and the latency rows
    METRICS_AXES = frozenset(range(11, 3 * LATENCY_ROWS))

    def __init__(self, sc: Scenario, *, n: int | None = None, rows: int = 4) -> None:
        self.sc = sc
        self.n = sc.n_robots if n is None else n
        self.rows = rows
        self.k: int | None = None
        # white whatever a matplotlibrc says: report workers stack bands on it (drawing.py)
        self.fig = Figure(figsize=(FIGSIZE[0], FIGSIZE[1] * rows / 4), dpi=DPI, facecolor="white")
        Canvas(self.fig)
        grid = dict(GRID)
        grid["top"] = 1.0 - (1.0 - GRID["top"]) * 4 / rows  # the suptitle keeps its height
        self.axes = axes = self.fig.subplots(rows, 3, gridspec_kw=grid).ravel()
        self.colors = robot_colors(self.n)

        _panel_xy_frame(axes[0], sc)
        ylabels = ("x [m]", "y [m]", "θ [rad] (unwrapped)")
        for j, ylabel in enumerate(ylabels):
            ax = axes[1 + j]
            _time_axes(ax, PANEL_TITLES[1 + j], ylabel)
            ax.legend(
                handles=[
                    Line2D([], [], color="0.3", lw=_LW, label="robot"),
                    Line2D([], [], color="0.3", lw=_LW_REF, ls="--", label="desired (tracked)"),
                ],
                loc="best",
                fontsize=7,
            )
        # plain text, not mathtext ($x_d$): matplotlib builds its math parser on
        # first use, 0.035 s of CPU in a report worker's frame, a third of its
        # band's layout (docs/performance.md, "the report's frame, lighter")
        ylabels = ("x_d − x [m]", "y_d − y [m]", "θ_d − θ [rad], wrapped to (−π, π]")
        for j, ylabel in enumerate(ylabels):
            ax = axes[4 + j]
            _time_axes(ax, PANEL_TITLES[4 + j], ylabel)
            ax.axhline(0.0, color="0.5", lw=0.6)
        axes[6].set_ylim(-1.1 * np.pi, 1.1 * np.pi)
        axes[6].set_yticks(
            [-np.pi, -np.pi / 2, 0, np.pi / 2, np.pi], ["−π", "−π/2", "0", "π/2", "π"]
        )
        _time_axes(axes[7], PANEL_TITLES[7], "v [m/s]")
        _time_axes(axes[8], PANEL_TITLES[8], "ω [rad/s]")
        _panel_freeze_frame(axes[9], self.n)
        _time_axes(axes[10], PANEL_TITLES[10], "distance [m]")
        axes[11].set_label(INFO_LABEL)
        axes[11].axis("off")
        for ax in axes[:11]:
            # the draw makes a tick (a deep copy of the first: five artists) for
            # each one it lacks, a fifth of its time; made here, the frame pays
            # for them, which report workers build while the run is simulated
            # (drawing.py). A tick the draw does not need is not drawn.
            ax.xaxis.get_major_ticks(TICKS_AHEAD)
            ax.yaxis.get_major_ticks(TICKS_AHEAD)

    def add_trajectory(self, tr: Trajectory, only: Container[int] | None = None) -> None:
        """Panels (a)–(k) from tr's K ≥ 1 samples of self.n robots (build_figure's tr);
        only: those of these indices into self.axes (0 = a, …, 10 = k)."""
        k, n = tr.pose.shape[0], tr.pose.shape[1]
        if k == 0 or n != self.n:
            raise ValueError(f"a report of {self.n} robots cannot draw {k} samples of {n}")
        self.k = k
        axes, colors, t = self.axes, self.colors, tr.t
        mk = "o" if k == 1 else None  # a single sample is a point, not a line

        def want(i: int) -> bool:
            return only is None or i in only

        if want(0):
            _panel_xy(axes[0], tr, self.sc, colors)
        coords = [(tr.pose[..., 0], tr.desired[..., 0]), (tr.pose[..., 1], tr.desired[..., 1])]
        if want(3):
            coords.append(unwrapped_headings(tr.pose[..., 2], tr.desired[..., 2]))
        for j, (actual, ref) in enumerate(coords):
            if want(1 + j):
                _plot_series(axes[1 + j], t, actual, colors, marker=mk)
                _plot_series(axes[1 + j], t, ref, colors, lw=_LW_REF, ls="--", alpha=0.7)
        for j in range(3):
            if want(4 + j):
                e = tr.desired[..., j] - tr.pose[..., j]
                _plot_series(axes[4 + j], t, wrap_angle(e) if j == 2 else e, colors, marker=mk)
        if want(7):
            _plot_series(axes[7], t, tr.v, colors, marker=mk)
        if want(8):
            _plot_series(axes[8], t, tr.w, colors, marker=mk)
        if want(9):
            _panel_freeze(axes[9], tr, colors)
        if want(10):
            _panel_distances(axes[10], tr, self.sc)

    def add_metrics(
        self,
        metrics: Mapping[str, Any] | None,
        latency: Mapping[str, Any] | None = None,
        only: Container[int] | None = None,
    ) -> Figure:
        """The suptitle (with panel 0), the text cell (11) and (rows =
        LATENCY_ROWS) the latency rows (12–14, 15–16); returns the figure.
        only: as in add_trajectory."""
        if self.k is None:
            raise ValueError("add_trajectory first")
        if bool(latency) != (self.rows == LATENCY_ROWS):
            raise ValueError(f"a report of {self.rows} rows, latency given: {bool(latency)}")

        def want(i: int) -> bool:
            return only is None or i in only

        if want(0):
            _suptitle(self.fig, self.sc, self.n, metrics)
        if want(11):
            _panel_info(self.axes[11], self.sc, self.k, metrics)
        if latency:
            axes = self.axes
            dist = latency.get("distributions") or {}
            if want(12):
                _panel_distribution(axes[12], LATENCY_TITLES[0], dist.get("sense_act_ms"), "ms")
            if want(13):
                view = _age_view(latency)
                _panel_distribution(axes[13], view.title, dist.get(view.bins), view.xlabel)
            if want(14):
                _panel_latency_info(axes[14], latency)
            if want(15):
                _panel_over_time(axes[15], OVER_TIME_TITLES[0], latency, "sense_act_ms", "ms")
            if want(16):
                view = _age_view(latency)
                _panel_over_time(axes[16], OVER_TIME_TITLES[1], latency, view.bins, view.xlabel)
            if want(17):
                axes[17].axis("off")  # the last cell of the grid: nothing more to show
        return self.fig

    def show_only(self, only: Container[int] | None) -> None:
        """Draw only these axes (and the suptitle with axes 0); None: all of them.

        Two processes may each draw some rows of the same figure: where their
        ink does not meet, the rows of the two images make the one-pass image.
        """
        for i, ax in enumerate(self.axes):
            ax.set_visible(only is None or i in only)
        sup = self.fig._suptitle  # None until add_metrics(…, only ∋ 0)
        if sup is not None:
            sup.set_visible(only is None or 0 in only)


def build_figure(
    tr: Trajectory,
    sc: Scenario,
    metrics: Mapping[str, Any] | None = None,
    latency: Mapping[str, Any] | None = None,
) -> Figure:
    """Fig. 9 (a)–(k) of the paper for one run, on an Agg canvas.

    tr: K samples of N robots — t (K,) s; pose, desired (K, N, 3) [x m, y m,
    θ rad]; v (K, N) m/s; w (K, N) rad/s; frozen (K, N) bool; leader (K, 3).
    sc: the scenario (radius/range (N,) m, obstacles (M, 2) m, their radius
    and range (M,) m). metrics: optional `compute_metrics` output, summarised
    in the suptitle and listed in the 12th cell.

    Errors (e)–(g) are desired − actual w.r.t. the recorded `desired`, the
    reference actually tracked (held while frozen); (g) is wrapped to (−π, π].
    Time series are min–max decimated to ≤ MAX_POINTS points per line. With
    K = 0 the figure only says "no samples". latency: a run's latency.json,
    drawn as a fifth row of distributions and a sixth of both over time (the
    figure grows by half).
    """
    rows = LATENCY_ROWS if latency else 4
    k, n = tr.pose.shape[0], tr.pose.shape[1]
    if k == 0:
        fig = Figure(figsize=(FIGSIZE[0], FIGSIZE[1] * rows / 4), dpi=DPI)
        Canvas(fig)
        _suptitle(fig, sc, n, metrics)
        ax = fig.add_subplot(1, 1, 1)
        ax.axis("off")
        ax.text(0.5, 0.5, "no samples", ha="center", va="center", fontsize=40, color="0.4",
                transform=ax.transAxes)  # fmt: skip
        return fig
    report = Report(sc, n=n, rows=rows)
    report.add_trajectory(tr)
    return report.add_metrics(metrics, latency)


SOFTWARE = f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/"  # as savefig's


def render_png(fig: Figure, path: str | Path) -> Path:
    """Draw `fig` on its Agg canvas and save it as a PNG at `path` (save_png)."""
    fig.canvas.draw()
    return save_png(np.asarray(fig.canvas.buffer_rgba()), path, fig.dpi, SOFTWARE)


def write_report(
    tr: Trajectory,
    sc: Scenario,
    path: str | Path,
    metrics: Mapping[str, Any] | None = None,
    latency: Mapping[str, Any] | None = None,
) -> Path:
    """Render `build_figure(tr, sc, metrics, latency)` to a PNG at `path` (parents
    created); returns it.

    The image is FIGSIZE × DPI = 1620 × 1800 pixels (× 2700 with latency).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return render_png(build_figure(tr, sc, metrics, latency), path)
