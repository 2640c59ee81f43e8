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
"""

from __future__ import annotations

from typing import Any

import numpy as np

from zenform.outputs.histogram import Histogram


class Latency:
    """Sense→act histograms, over all robots and per robot."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.sense_act = Histogram()
        self.sense_act_robot = [Histogram() for _ in range(n)]
        # the oldest neighbour pose of each telemetry sample (20 Hz of sim time)
        self.pose_age = Histogram()
        # the same poses' age in simulation time: in lockstep an injected delay
        # is whole steps of it, while the wall clock says only how fast the run went
        self.pose_age_sim = Histogram()
        # each robot's poses sent so far, as its telemetry said: (sim time s, count)
        self.poses_sent: list[list[tuple[float, int]]] = [[] for _ in range(n)]

    def add(self, robot: int, seconds: float) -> None:
        self.sense_act.add(seconds)
        self.sense_act_robot[robot].add(seconds)

    def telemetry(self, values: dict[str, Any], robot: int, t: float) -> None:
        """An agent's telemetry values: its oldest neighbour's pose age (ms, raw)
        and how many poses it has sent."""
        for key, hist in (("pose_age_ms", self.pose_age), ("pose_age_sim_ms", self.pose_age_sim)):
            age = values.get(key)
            if isinstance(age, int | float) and not isinstance(age, bool):
                hist.add(1e-3 * float(age))
        sent = values.get("poses_sent")
        if isinstance(sent, int) and not isinstance(sent, bool) and 0 <= robot < self.n:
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
                "pose_age_ms": {q: s.get(f"pose_age_ms_{q}") for q in ("p50", "p99", "max")},
                "pose_age_sim_ms": {
                    q: s.get(f"pose_age_sim_ms_{q}") for q in ("p50", "p99", "max")
                },
                "missed_deadlines": s.get("missed_deadlines"),
                "ticks": s.get("ticks"),
                "computes": s.get("computes"),
                "dropped_messages": s.get("dropped"),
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
                    "clock": "worldsim's: receiver and sender corrected by their measured "
                    "offsets (agents.<i>.clock; an offset within its error bound is 0)",
                    "sampled": "the oldest neighbour pose of each telemetry message",
                },
                "pose_age_sim_ms": {
                    **self.pose_age_sim.bins(),
                    "clock": "the run's simulation time: the agent's time minus the "
                    "pose's stamp (in lockstep an injected delay shows here)",
                    "sampled": "the oldest neighbour pose of each telemetry message",
                },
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
