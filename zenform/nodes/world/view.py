"""The live view (a zenform.outputs.rerun_log.RerunLogger), or none."""

from __future__ import annotations

from typing import Any

import numpy as np

from zenform.config.scenario import Scenario
from zenform.nodes.world.events import level

# telemetry value → the RUNTIME_SERIES name it is logged under
_RUNTIME = {"E_x": "E_x", "E_y": "E_y", "pose_age_ms": "pose_age_ms"}


class LiveView:
    """Sends the live view the world and its blueprint once, a frame every
    `period` s of simulation time and every event; does nothing without a viewer.

    Entity paths and series are those of `RerunLogger.log_trajectory` (what
    `zenform simulate --rrd` writes), plus the RUNTIME_SERIES only a
    distributed run has.
    """

    def __init__(self, viz: Any, sc: Scenario, period: float = 0.1) -> None:
        self.viz, self.sc = viz, sc
        self.every = max(1, round(period / sc.dt))

    def start(self) -> None:
        if self.viz is None:
            return
        from zenform.outputs.rerun_log import (  # rerun only when there is a view
            RUNTIME_SERIES,
            TRAJECTORY_SERIES,
            default_blueprint,
        )

        self.viz.log_static_world(self.sc)
        self.viz.send_blueprint(
            default_blueprint(range(self.sc.n_robots), (*TRAJECTORY_SERIES, *RUNTIME_SERIES))
        )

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
        from zenform.outputs.rerun_log import series_values

        sc, t = self.sc, k * self.sc.dt
        n = len(pose)
        self.viz.log_robots(
            t, pose, np.arange(n), sc.radius, sc.range, desired=desired, frozen=frozen
        )
        if np.isfinite(leader).all():
            self.viz.log_leader(t, leader)
        series = series_values(
            pose[None], desired[None], cmd[None, :, 0], cmd[None, :, 1], frozen[None],
            np.asarray(leader, dtype=np.float64)[None], sc,
        )  # fmt: skip
        for i in range(n):
            vals = tel_values[i]
            row = {name: float(v[0, i]) for name, v in series.items()}
            row.update({name: float(vals[q]) for q, name in _RUNTIME.items() if q in vals})
            self.viz.log_scalars(t, i, row)

    def event(self, t: float, kind: str, data: dict[str, Any]) -> None:
        if self.viz is not None:
            detail = ", ".join(f"{k}={v}" for k, v in data.items())
            self.viz.log_event(t, f"{kind} {detail}".strip(), level=level(kind))

    def close(self) -> None:
        if self.viz is not None:
            self.viz.close()
