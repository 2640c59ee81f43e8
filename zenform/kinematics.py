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

# Below this |ω·dt| the arc formula loses precision to cancellation
# (sin(θ+ωdt) − sin θ is ~ωdt while v/ω is huge); the second-order midpoint
# rule is then exact to ~(ωdt)² relative, far below float resolution.
STRAIGHT_EPS = 1e-9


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
    w = np.asarray(w, dtype=np.float64)
    dth = w * dt
    th1 = th + dth
    arc = np.abs(dth) > STRAIGHT_EPS
    # Division only where the arc branch is taken; elsewhere w may be 0.
    w_safe = np.where(arc, w, 1.0)
    ratio = v / w_safe
    mid = th + 0.5 * dth
    vdt = v * dt
    dx = np.where(arc, ratio * (np.sin(th1) - np.sin(th)), vdt * np.cos(mid))
    dy = np.where(arc, -ratio * (np.cos(th1) - np.cos(th)), vdt * np.sin(mid))
    out = np.empty(np.broadcast_shapes(pose.shape, (*np.shape(dx), 3)), dtype=np.float64)
    out[..., 0] = x + dx
    out[..., 1] = y + dy
    out[..., 2] = wrap_angle(th1)
    return out
