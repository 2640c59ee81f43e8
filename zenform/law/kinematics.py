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
