"""Unicycle kinematics with an exact zero-order hold.

The robot model is the paper's eq. 1: ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω. For a
command (v, ω) held constant over dt the solution is a circular arc, integrated
here in closed form so that the reference simulator, worldsim and the leader
all agree to the last bit whatever their step.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

try:  # np.count_nonzero without its Python wrapper: a third of the cost on a few robots
    from numpy._core.multiarray import count_nonzero
except ImportError:  # numpy 1.x
    count_nonzero = np.count_nonzero

# Below this |ω·dt| the arc formula loses precision to cancellation
# (sin(θ+ωdt) − sin θ is ~ωdt while v/ω is huge); the second-order midpoint
# rule is then exact to ~(ωdt)² relative, far below float resolution.
STRAIGHT_EPS = 1e-9

# What a base applies at most when the scenario sets no v_max / w_max: far
# beyond any robot of this project, small enough that the integrator stays
# finite (a finite 1e308 m/s times dt overflows it). worldsim clamps every
# command to it (zenform/nodes/world/physics.py), and so does the reference
# simulator, so both move a robot alike even when the unsaturated law asks
# for more (it can, near the APF's singular radius).
V_BOUND = 100.0  # m/s
W_BOUND = 100.0  # rad/s


class BaseBounds:
    """What a base applies at most: the scenario's v_max / w_max, never more
    than V_BOUND / W_BOUND. worldsim's bases clamp every command with it, and
    an agent predicting its own pose clamps what it sent the same way."""

    def __init__(self, v_max: float = V_BOUND, w_max: float = W_BOUND) -> None:
        self.v_max = min(v_max, V_BOUND)
        self.w_max = min(w_max, W_BOUND)

    def clamp(self, v: float, w: float) -> tuple[float, float]:
        """The command (v m/s, ω rad/s) as the base applies it."""
        return min(max(v, -self.v_max), self.v_max), min(max(w, -self.w_max), self.w_max)


def wrap_angle(a: FloatArray | float) -> FloatArray:
    """Wrap angles (rad) to (−π, π]; any shape."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=np.float64), 2.0 * np.pi)


def integrate_unicycle(
    pose: FloatArray, v: FloatArray | float, w: FloatArray | float, dt: float | FloatArray
) -> FloatArray:
    """Advance unicycle poses over dt with (v, ω) held constant.

    Args:
        pose: (..., 3) poses [x (m), y (m), θ (rad)].
        v: linear velocity (m/s), broadcastable to pose[..., 0].
        w: angular velocity (rad/s), broadcastable to pose[..., 0].
        dt: hold time (s), scalar or broadcastable.

    Returns:
        (..., 3) new poses, θ wrapped to (−π, π].
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape[-1] != 3:
        raise ValueError(f"pose must have shape (..., 3), got {pose.shape}")
    x, y, th = pose[..., 0], pose[..., 1], pose[..., 2]
    v = np.asarray(v, dtype=np.float64)
    dth = np.asarray(w, dtype=np.float64) * dt
    th1 = th + dth
    arc = np.abs(dth) > STRAIGHT_EPS
    # Only the branches in use are evaluated: this runs once per control step.
    if count_nonzero(arc) == arc.size:
        ratio = v * dt / dth  # = v/ω
        dx = ratio * (np.sin(th1) - np.sin(th))
        dy = ratio * (np.cos(th) - np.cos(th1))
    else:
        mid = th + 0.5 * dth
        vdt = v * dt
        dx = vdt * np.cos(mid)
        dy = vdt * np.sin(mid)
        if count_nonzero(arc):
            ratio = vdt / np.where(arc, dth, 1.0)
            dx = np.where(arc, ratio * (np.sin(th1) - np.sin(th)), dx)
            dy = np.where(arc, ratio * (np.cos(th) - np.cos(th1)), dy)
    # written in place: per call this is most of the cost for a few robots
    same = dx.shape == th.shape
    shape = pose.shape if same else np.broadcast_shapes(pose.shape, (*np.shape(dx), 3))
    out = np.empty(shape, dtype=np.float64)
    np.add(x, dx, out=out[..., 0])
    np.add(y, dy, out=out[..., 1])
    np.subtract(np.pi, np.mod(np.pi - th1, 2.0 * np.pi), out=out[..., 2])  # wrap_angle(th1)
    return out


class ArcStep:
    """`integrate_unicycle` of a loop's n poses in place (its pose buffer),
    for a loop that already has sin θ and cos θ: the same operations on the
    same values, so the same bits, in fewer numpy calls (buffers and views
    made once; x and y advanced as one (2, n) array).

    The caller leaves sin θ in `sin_th` and cos θ in `cos_th` before each call
    (zenform.law.control.FreeStep computes them there). Robots that turn
    (|ω·dt| > STRAIGHT_EPS, almost all of a formation under the law's
    excitation) take the arc; the few that do not (one step in nine of the
    paper's has one) the straight line at the mid heading, computed for them
    alone: integrate_unicycle's two branches, element by element.
    """

    def __init__(self, pose: FloatArray, dt: float) -> None:
        n = pose.shape[0]
        self._xy_T, self._th = pose[:, :2].T, pose[:, 2]
        self.dt = np.array(dt)
        # rows [sin θ₁, cos θ] − [sin θ, cos θ₁] = the arc's [Δx, Δy] / (v/ω)
        self._a, self._b = np.empty((2, n)), np.empty((2, n))
        self.cos_th, self.sin_th = self._a[1], self._b[0]
        self._sin_th1, self._cos_th1 = self._a[0], self._b[1]
        # rows [v·dt, ω·dt]: the arc's radius times ω·dt, and its angle
        self._steps = np.empty((2, n))
        self._ratio, self._dth, self._th1 = self._steps[0], self._steps[1], np.empty(n)
        self._abs, self._arc = np.empty(n), np.empty(n, dtype=bool)
        # 0-d arrays: numpy converts a Python float operand on every call
        self._pi, self._two_pi = np.array(np.pi), np.array(2.0 * np.pi)
        self._eps = np.array(STRAIGHT_EPS)

    def __call__(self, v: FloatArray, w: FloatArray, vw: FloatArray | None = None) -> None:
        """vw: where v and w are its rows, (2, n): both scaled in one call."""
        dth, th1, ratio, a, b = self._dth, self._th1, self._ratio, self._a, self._b
        if vw is None:
            np.multiply(w, self.dt, dth)
            np.multiply(v, self.dt, ratio)  # v·dt/(ω·dt) = v/ω
        else:
            np.multiply(vw, self.dt, self._steps)
        np.abs(dth, self._abs)
        np.greater(self._abs, self._eps, self._arc)
        np.add(self._th, dth, th1)
        straight = None
        if count_nonzero(self._arc) != self._arc.size:
            straight = np.flatnonzero(~self._arc)
            vdt = ratio[straight]
            mid = self._th[straight] + 0.5 * dth[straight]
            dth[straight] = 1.0  # integrate_unicycle's np.where(arc, dth, 1.0)
        np.divide(ratio, dth, ratio)
        np.sin(th1, self._sin_th1)
        np.cos(th1, self._cos_th1)
        np.subtract(a, b, a)
        np.multiply(ratio, a, a)
        if straight is not None:
            a[0, straight] = vdt * np.cos(mid)
            a[1, straight] = vdt * np.sin(mid)
        np.add(self._xy_T, a, self._xy_T)
        np.subtract(self._pi, th1, th1)  # wrap_angle
        np.mod(th1, self._two_pi, th1)
        np.subtract(self._pi, th1, self._th)
