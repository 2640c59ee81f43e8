"""The centralized reference simulator: all robots stepped together.

Time semantics (shared with the distributed runtime): at step k, t = k·dt;
the control is computed from the state at t and held over [t, t+dt); the
sample recorded for step k is the state at t and the command applied from t.
"""

from __future__ import annotations

import io
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from zenform.config.scenario import Scenario
from zenform.law.control import FreezeState, control_step, repulsion
from zenform.law.kinematics import FloatArray, integrate_unicycle

Progress = Callable[[int, int], None]


@dataclass
class Trajectory:
    """Samples of a run (K samples, N robots).

    t (K,) s; pose, desired (K, N, 3) [x, y, θ] where desired is the reference
    the robot tracked (held while frozen); v (K, N) m/s; w (K, N) rad/s;
    frozen (K, N) bool; leader (K, 3) the leader pose.
    """

    t: FloatArray
    pose: FloatArray
    desired: FloatArray
    v: FloatArray
    w: FloatArray
    frozen: np.ndarray
    leader: FloatArray

    FIELDS = ("t", "pose", "desired", "v", "w", "frozen", "leader")

    def save(self, path: str | Path) -> None:
        """An .npz (np.load reads it) whose arrays are deflated only where that pays.

        Poses and commands are noisy float64 that zlib shrinks by 10-25 % at
        several times the cost of writing them; times, references, flags and
        the leader shrink 2 to 100 fold. A 64 kB probe of each array decides.
        """
        with zipfile.ZipFile(path, "w", allowZip64=True) as zf:
            for f in self.FIELDS:
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asarray(getattr(self, f)), allow_pickle=False)
                data = buf.getbuffer()
                probe = bytes(data[:65536])
                pays = len(zlib.compress(probe, 1)) < 0.7 * len(probe)
                zf.writestr(
                    f"{f}.npy",
                    data,
                    compress_type=zipfile.ZIP_DEFLATED if pays else zipfile.ZIP_STORED,
                    compresslevel=1 if pays else None,
                )

    @staticmethod
    def load(path: str | Path) -> Trajectory:
        with np.load(path) as z:
            return Trajectory(**{f: z[f] for f in Trajectory.FIELDS})


def live_desired(leader_pose: FloatArray, displacements: FloatArray) -> FloatArray:
    """(N, 3) live desired poses [x_l + d_x, y_l + d_y, θ_l] (eq 2)."""
    out = np.empty((displacements.shape[0], 3))
    out[:, :2] = leader_pose[:2] + displacements
    out[:, 2] = leader_pose[2]
    return out


def simulate(
    sc: Scenario,
    *,
    log_every: int = 1,
    pair_finder: str = "auto",
    progress: Progress | None = None,
    steps: int | None = None,
) -> Trajectory:
    """Run the scenario centrally; returns every `log_every`-th sample.

    `steps` overrides the scenario's number of steps (for benchmarks).
    """
    if log_every < 1:
        raise ValueError(f"log_every = {log_every}: expected an integer >= 1")
    from zenform.law.pairs import make_pair_finder  # scipy only where pairs are searched

    n, m = sc.n_robots, sc.n_obstacles
    k_total = sc.n_steps if steps is None else steps
    finder = make_pair_finder(pair_finder, n, sc.obstacles, sc.body_radius(), sc.body_range())
    t_all = np.arange(k_total) * sc.dt
    lead_pose, lead_v, lead_w = sc.leader.states(t_all)

    n_log = (k_total + log_every - 1) // log_every
    tr = Trajectory(
        t=t_all[::log_every].copy(),
        pose=np.empty((n_log, n, 3)),
        desired=np.empty((n_log, n, 3)),
        v=np.empty((n_log, n)),
        w=np.empty((n_log, n)),
        frozen=np.empty((n_log, n), dtype=bool),
        leader=lead_pose[::log_every].copy(),
    )
    pose = np.array(sc.poses, dtype=np.float64)
    bodies = np.empty((n + m, 2))
    bodies[n:] = sc.obstacles
    state = FreezeState.initial(n)
    report_every = max(1, k_total // 200)
    block = 1024  # live desired poses are computed a block of steps at a time
    lives = np.empty((block, n, 3))
    # Per step, numpy's call overhead is the cost (n = 15): what does not change
    # is looked up once; times and leader speeds as Python floats (the same values).
    times, speeds, turns = t_all.tolist(), lead_v.tolist(), lead_w.tolist()
    robots = bodies[:n]  # a view: the robots' rows of bodies
    log_pose, log_desired, log_v, log_w, log_frozen = tr.pose, tr.desired, tr.v, tr.w, tr.frozen
    params = sc.control
    for k in range(k_total):
        t = times[k]
        if k % block == 0:  # the same sums as live_desired, vectorised over steps
            b = lead_pose[k : k + block]
            lives[: b.shape[0], :, :2] = b[:, None, :2] + sc.displacements[None]
            lives[: b.shape[0], :, 2] = b[:, None, 2]
        bodies[:n] = pose[:, :2]
        grad, inside, _ = repulsion(pose[:, :2], bodies, finder.pairs(robots))
        live = lives[k % block]
        out, state = control_step(pose, live, speeds[k], turns[k], grad, inside, state, t, params)
        if k % log_every == 0:
            s = k // log_every
            log_pose[s] = pose
            log_desired[s] = out.ref
            log_v[s] = out.v
            log_w[s] = out.w
            log_frozen[s] = state.frozen
        pose = integrate_unicycle(pose, out.v, out.w, sc.dt)
        if progress is not None and (k % report_every == 0 or k == k_total - 1):
            progress(k + 1, k_total)
    return tr
