"""The live view (a zenform.outputs.rerun_log.RerunLogger), or none."""

from __future__ import annotations

from typing import Any

import numpy as np

from zenform.config.scenario import Scenario
from zenform.nodes.world.events import level


class LiveView:
    """Sends the live view the world once, a frame every `period` s of
    simulation time and every event; does nothing without a viewer."""

    def __init__(self, viz: Any, sc: Scenario, period: float = 0.1) -> None:
        self.viz, self.sc = viz, sc
        self.every = max(1, round(period / sc.dt))

    def start(self) -> None:
        if self.viz is not None:
            self.viz.log_static_world(self.sc)

    def frame(
        self,
        k: int,
        pose: np.ndarray,
        desired: np.ndarray,
        frozen: np.ndarray,
        cmd: np.ndarray,
        leader: np.ndarray,
        tel_values: list[dict[str, Any]],
    ) -> None:
        """Step k's robots, leader and each robot's scalars, if a frame is due."""
        if self.viz is None or k % self.every:
            return
        sc, t = self.sc, k * self.sc.dt
        n = len(pose)
        self.viz.log_robots(
            t, pose, np.arange(n), sc.radius, sc.range, desired=desired, frozen=frozen
        )
        if np.isfinite(leader).all():
            self.viz.log_leader(t, leader)
        for i in range(n):
            vals = tel_values[i]
            series = {q: float(vals[q]) for q in ("E_x", "E_y", "e_theta") if q in vals}
            series.update(v=float(cmd[i, 0]), w=float(cmd[i, 1]), frozen=float(frozen[i]))
            if "pose_age_ms" in vals:
                series["pose_age_ms"] = float(vals["pose_age_ms"])
            self.viz.log_scalars(t, i, series)

    def event(self, t: float, kind: str, data: dict[str, Any]) -> None:
        if self.viz is not None:
            detail = ", ".join(f"{k}={v}" for k, v in data.items())
            self.viz.log_event(t, f"{kind} {detail}".strip(), level=level(kind))

    def close(self) -> None:
        if self.viz is not None:
            self.viz.close()
