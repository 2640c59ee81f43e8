"""Sense→act latency, and the latency.json of a run.

Measured on worldsim's own clock: from the wall time it published the
odometry a command was computed from to the wall time the command arrived
and was latched (a robot base applies a command on receipt). The agents'
own figures (pose ages, missed deadlines) come in their summaries; the
pose-age distribution is built here from the ages their telemetry carries.

Pose ages are an agent's wall clock minus the sender's stamp, both put on
worldsim's clock by each node's measured offset (zenform.nodes.clocksync;
per agent in agents.<i>.clock), so across hosts they are off by at most the
two offsets' error bounds. A sender that does not correct its stamps (an
outside program) is compared on its own clock.

Both are also kept over the run (`OverTime`): p50, p99 and max per bin of the
run's time, the time worldsim had reached when each sample arrived.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from zenform.outputs.histogram import Histogram

# bins of the over-time series: at least 1 s of the run's time, and at most
# OVER_TIME_BINS of them (a panel is ~470 pixels wide)
OVER_TIME_BINS = 250


def over_time_bin(duration: float) -> float:
    """The over-time series' bin width (s of simulation time) for a run of `duration` s."""
    return max(1.0, duration / OVER_TIME_BINS)


class OverTime:
    """Percentiles of samples (s) per bin of the run's time, streamed.

    Samples come in time order (worldsim's step on arrival only grows), so only
    the open bin's are kept: a run's worth of bins costs a few numbers each.
    A sample of an earlier time than the open bin's (none in a run) joins it.
    """

    def __init__(self, bin_s: float) -> None:
        self.bin_s = bin_s
        self._open = -1
        self._buf: list[float] = []
        self._rows: list[tuple[float, float, float, float, int]] = []

    def add(self, t: float, x: float) -> None:
        if not (math.isfinite(t) and math.isfinite(x)):
            return
        b = max(0, int(t // self.bin_s))
        if b > self._open:
            self._close()
            self._open = b
        self._buf.append(max(0.0, x))

    def _close(self) -> None:
        if not self._buf:
            return
        x = np.sort(np.asarray(self._buf, dtype=np.float64)) * 1e3
        self._buf = []
        # nearest-rank percentiles: a value some sample of the bin had
        p50, p99 = (float(x[max(0, math.ceil(q * x.size) - 1)]) for q in (0.5, 0.99))
        self._rows.append((self._open * self.bin_s, p50, p99, float(x[-1]), int(x.size)))

    def series(self) -> dict[str, list[float] | list[int]]:
        """{"t_s": bin starts, "p50", "p99", "max" (ms), "count"}: the bins with samples."""
        self._close()
        cols = list(zip(*self._rows, strict=True)) if self._rows else [[]] * 5
        names = ("t_s", "p50", "p99", "max", "count")
        return {name: list(col) for name, col in zip(names, cols, strict=True)}


WORLD, RAW = "worldsim's", "raw"  # the clock an agent's wall-clock pose ages are on


def _age_clock(summary: dict[str, Any]) -> str | None:
    """The clock of an agent's wall-clock pose ages; None without its summary."""
    if not summary:
        return None
    return WORLD if summary.get("clock_measured") is True else RAW


class Latency:
    """Sense→act histograms, over all robots and per robot, and over time."""

    def __init__(self, n: int, duration: float = 0.0) -> None:
        self.n = n
        self.bin_s = over_time_bin(duration)
        self.sense_act_over = OverTime(self.bin_s)
        self.pose_age_over = OverTime(self.bin_s)
        self.pose_age_sim_over = OverTime(self.bin_s)
        self.sense_act = Histogram()
        self.sense_act_robot = [Histogram() for _ in range(n)]
        # the oldest neighbour pose of each telemetry sample (20 Hz of sim time)
        self.pose_age = Histogram()
        # the same poses' age in simulation time: in lockstep an injected delay
        # is whole steps of it, while the wall clock says only how fast the run went
        self.pose_age_sim = Histogram()
        # the same per robot, so agents can be compared and plotted one by one
        self.pose_age_robot = [Histogram() for _ in range(n)]
        self.pose_age_sim_robot = [Histogram() for _ in range(n)]
        # each robot's poses sent so far, as its telemetry said: (sim time s, count)
        self.poses_sent: list[list[tuple[float, int]]] = [[] for _ in range(n)]

    def add(self, robot: int, seconds: float, now_t: float) -> None:
        """A command's sense→act latency (s); now_t: the run's time worldsim is at."""
        self.sense_act.add(seconds)
        self.sense_act_robot[robot].add(seconds)
        self.sense_act_over.add(now_t, seconds)

    def telemetry(self, values: dict[str, Any], robot: int, t: float, now_t: float) -> None:
        """An agent's telemetry values (of its time t): its oldest neighbour's pose
        age (ms, raw) and how many poses it has sent; now_t: the run's time worldsim is at."""
        mine = 0 <= robot < self.n
        for key, hist, over, per_robot in (
            ("pose_age_ms", self.pose_age, self.pose_age_over, self.pose_age_robot),
            ("pose_age_sim_ms", self.pose_age_sim, self.pose_age_sim_over, self.pose_age_sim_robot),
        ):
            age = values.get(key)
            if isinstance(age, int | float) and not isinstance(age, bool):
                seconds = 1e-3 * float(age)
                hist.add(seconds)
                over.add(now_t, seconds)
                if mine:
                    per_robot[robot].add(seconds)
        sent = values.get("poses_sent")
        if isinstance(sent, int) and not isinstance(sent, bool) and mine:
            self.poses_sent[robot].append((t, sent))

    def pose_series(self, summaries: dict[int, dict[str, Any]], t_end: float) -> list[Any]:
        """Per robot (times s, poses sent by then), the summary's total at t_end."""
        out = []
        for i in range(self.n):
            pts = sorted(self.poses_sent[i])
            total = summaries.get(i, {}).get("poses_sent")
            if isinstance(total, int) and not isinstance(total, bool):
                pts.append((t_end, total))
            out.append((np.array([p[0] for p in pts]), np.array([p[1] for p in pts])))
        return out

    def report(
        self,
        summaries: dict[int, dict[str, Any]],
        *,
        mode: str,
        speed: float,
        settings: dict[str, Any],
        dropped: dict[str, int],
        step_timeouts: int,
        watchdog_stops: int,
    ) -> dict[str, Any]:
        """latency.json: worldsim's figures and each agent's summary (None where missing)."""
        agents: dict[str, Any] = {}
        for i in range(self.n):
            s = summaries.get(i, {})
            agents[str(i)] = {
                "sense_act_ms": self.sense_act_robot[i].summary(),
                "sense_act_ms_bins": self.sense_act_robot[i].bins(),
                "pose_age_ms": {
                    **{q: s.get(f"pose_age_ms_{q}") for q in ("p50", "p99", "max")},
                    # on worldsim's clock only if this agent measured its offset;
                    # an outside agent's summary may not say: its ages are raw
                    "clock": _age_clock(s),
                },
                "pose_age_sim_ms": {
                    q: s.get(f"pose_age_sim_ms_{q}") for q in ("p50", "p99", "max")
                },
                # worldsim's bins of its telemetry's oldest pose ages, wall and sim
                "pose_age_ms_bins": self.pose_age_robot[i].bins(),
                "pose_age_sim_ms_bins": self.pose_age_sim_robot[i].bins(),
                "missed_deadlines": s.get("missed_deadlines"),
                "ticks": s.get("ticks"),
                "computes": s.get("computes"),
                "dropped_messages": s.get("dropped"),
                # its realtime rings found full (over Zenoh: pumps that found one full)
                "ring_overflow": s.get("ring_overflow"),
                "interest": s.get("interest"),
                "in_range_unheard": s.get("in_range_unheard"),
                "redeclares": s.get("redeclares"),
                "poses_sent": s.get("poses_sent"),
                # predict = "law": poses heard away from the agent's copy, and how far
                "law": {
                    "corrections": s.get("law_corrections"),
                    "correction_rms_m": s.get("law_correction_rms_m"),
                    "correction_max_m": s.get("law_correction_max_m"),
                },
                # worldsim's wall clock minus the agent's, and the bound of its error
                "clock": {
                    "measured": s.get("clock_measured"),
                    "offset_ms": s.get("clock_offset_ms"),
                    "error_ms": s.get("clock_error_ms"),
                },
                "summary_received": bool(s),
            }

        raw = sorted(int(i) for i, a in agents.items() if a["pose_age_ms"]["clock"] == RAW)
        clock = (
            "worldsim's: receiver and sender corrected by their measured offsets "
            "(agents.<i>.clock; an offset within its error bound is 0)"
        )
        if raw:
            clock += "; raw for the agents in raw_agents, whose offsets were not measured"

        def max_p99(key: str) -> float | None:  # over the agents that told one
            p99 = [a[key]["p99"] for a in agents.values() if a[key]["p99"] is not None]
            return max(p99) if p99 else None

        return {
            "mode": mode,
            "speed": speed,
            "settings": settings,
            "sense_act_ms": self.sense_act.summary(),
            # non-empty histogram bins (zenform.outputs.histogram.bin_edges reads them)
            "distributions": {
                "sense_act_ms": self.sense_act.bins(),
                "pose_age_ms": {
                    **self.pose_age.bins(),
                    "clock": clock,
                    # their ages compare two clocks uncorrected (another host's: raw)
                    "raw_agents": raw,
                    "sampled": "the oldest neighbour pose of each telemetry message",
                },
                "pose_age_sim_ms": {
                    **self.pose_age_sim.bins(),
                    "clock": "the run's simulation time: the agent's time minus the "
                    "pose's stamp (in lockstep an injected delay shows here)",
                    "sampled": "the oldest neighbour pose of each telemetry message",
                },
            },
            # the same samples per bin of the run's time (worldsim's on arrival)
            "over_time": {
                "bin_s": self.bin_s,
                "sense_act_ms": self.sense_act_over.series(),
                "pose_age_ms": self.pose_age_over.series(),
                "pose_age_sim_ms": self.pose_age_sim_over.series(),
            },
            "pose_age_ms_p99_max_over_agents": max_p99("pose_age_ms"),
            "pose_age_sim_ms_p99_max_over_agents": max_p99("pose_age_sim_ms"),
            "missed_deadlines_total": sum(a["missed_deadlines"] or 0 for a in agents.values()),
            # robots within R that an agent had not heard (spatial interest; 0 is exact)
            "in_range_unheard_total": sum(a["in_range_unheard"] or 0 for a in agents.values()),
            "worldsim_dropped": dropped,
            "step_timeouts": step_timeouts,
            "watchdog_stops": watchdog_stops,
            "agents": agents,
        }
