"""The control law of Kowalczyk & Kozłowski (2019), as pure functions.

The vectorised functions work on n controlled robots at once: the
centralized reference simulator calls them with n = N. The scalar path at the
end of the module (`repulsion1`, `control_step1`, ...) is the same equations
for one robot on floats, operation for operation, what a distributed agent
runs with its neighbours as bodies; the two agree bit for bit. Equation
numbers refer to the paper; the corrections of docs/paper-notes.md are applied:

* eq 11 sign: ∂V/∂p = −∂V/∂x, so the corrected error (eqs 8, 13, 17) is
  E_i = Rot(−θ_i)·(p_i − Σ_j ∇_{x_i} V_ij)   — the minus makes robots back off;
* eq 9 transforms P_i (eq 8), eq 14 second line ends in w_iy;
* Assumption 2 (freeze/refresh every t_u) and Assumption 3 (|v| ≥ v_t).

Only this module uses the paper's short names (e_x, E_y, c1, ...).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from zenform.law.kinematics import V_BOUND, W_BOUND, FloatArray, count_nonzero, wrap_angle

BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]

# The freeze clock compares differences of float times; a refresh due at
# exactly t_u must not slip one step because 1.13 − 0.13 = 0.99999...
_CLOCK_TOL = 1e-9
# [1, −1]: the signs of the rotation's off-diagonal terms in control_law
_FLIP = np.array([1.0, -1.0])


@dataclass(frozen=True)
class ControlParams:
    """Gains and rules of eq 18 and Assumptions 2–3.

    c1 (1/s) heading gain, c2 (1/s) position gain, t_u (s) refresh period of a
    frozen reference, v_t (m/s) minimum |v|; the excitation φ(t) is a pulse of
    `amplitude` (rad/s) with `period` (s) and `duty` (fraction high).
    v_max (m/s) and w_max (rad/s) optionally saturate the command (inf: the
    paper's law, unsaturated).
    """

    c1: float = 0.1
    c2: float = 0.5
    t_u: float = 1.0
    v_t: float = 0.01
    amplitude: float = 0.5
    period: float = 4.0
    duty: float = 0.8
    v_max: float = float("inf")
    w_max: float = float("inf")


@dataclass(frozen=True)
class FreezeState:
    """Assumption 2 state per robot.

    frozen (n,) bool: reference currently held; held (n, 3) the held desired
    pose [x, y, θ]; t_refresh (n,) time (s) the held pose was last taken.
    """

    frozen: BoolArray
    held: FloatArray
    t_refresh: FloatArray

    @staticmethod
    def initial(n: int) -> FreezeState:
        return FreezeState(
            frozen=np.zeros(n, dtype=bool),
            held=np.zeros((n, 3)),
            t_refresh=np.full(n, -np.inf),
        )


@dataclass(frozen=True)
class PairSet:
    """Interaction pairs: controlled robot pi[k] feels body pj[k].

    pi, pj (P,) int indices, sorted by (pi, pj) so that sums are reproducible;
    r, R (P,) the collision radius and APF range (m) of body pj[k].
    """

    pi: IntArray
    pj: IntArray
    r: FloatArray
    R: FloatArray

    @staticmethod
    def build(pi: IntArray, pj: IntArray, body_r: FloatArray, body_R: FloatArray) -> PairSet:
        order = np.lexsort((pj, pi))
        pi, pj = np.asarray(pi)[order], np.asarray(pj)[order]
        return PairSet(pi=pi, pj=pj, r=body_r[pj], R=body_R[pj])


# --- APF, eqs 6 and 7 -------------------------------------------------------


def apf_B(l: FloatArray, r: FloatArray | float, R: FloatArray | float) -> FloatArray:
    """Eq 6: B(l) = exp((l−r)/(l−R)) on r ≤ l < R, else 0. Distances in m."""
    l, r, R = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (l, r, R)))
    out = np.zeros(l.shape)
    m = (l >= r) & (l < R)
    out[m] = np.exp((l[m] - r[m]) / (l[m] - R[m]))
    return out


def apf_V(l: FloatArray, r: FloatArray | float, R: FloatArray | float) -> FloatArray:
    """Eq 7: V = B/(1−B); +inf at l = r, 0 outside (r, R)."""
    l, r, R = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (l, r, R)))
    out = np.zeros(l.shape)
    m = (l > r) & (l < R)
    z = (l[m] - r[m]) / (l[m] - R[m])
    out[m] = -np.exp(z) / np.expm1(z)  # 1 − e^z = −expm1(z), exact near l → r
    out[l == r] = np.inf
    return out


def apf_dVdl(l: FloatArray, r: FloatArray | float, R: FloatArray | float) -> FloatArray:
    """dV/dl = B (r−R) / ((l−R)² (1−B)²), negative on (r, R), 0 elsewhere (1/m)."""
    l, r, R = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (l, r, R)))
    out = np.zeros(l.shape)
    m = (l > r) & (l < R)
    out[m] = _dVdl_active(l[m], r[m], R[m])
    return out


def _dVdl_active(l: FloatArray, r: FloatArray, R: FloatArray) -> FloatArray:
    """dV/dl for l strictly inside (r, R); no masking."""
    a = l - R
    z = (l - r) / a
    em1 = np.expm1(z)
    return np.exp(z) * (r - R) / (a * a * em1 * em1)


def repulsion(
    pos: FloatArray, bodies: FloatArray, pairs: PairSet
) -> tuple[FloatArray, BoolArray, FloatArray]:
    """Summed APF gradient ŵ_i = Σ_j ∇_{x_i} V_ij (eq 8) and avoidance flags.

    Args:
        pos: (n, 2) positions of the controlled robots (m).
        bodies: (m, 2) positions of the bodies they may feel (m).
        pairs: which (robot, body) pairs to evaluate; pairs not listed
            contribute nothing, so a neighbour list only has to contain every
            pair closer than its body's R.

    Returns:
        grad (n, 2) gradient w.r.t. the robot's own position (1/m), pointing
        toward the bodies; inside (n,) True where some l_ij < R_j (Assumption
        2's "avoidance region", collision region included); l (P,) pair
        distances (m).
    """
    # Called once per step on a few hundred pairs, so numpy's per-call cost is
    # what counts: take() gathers the same rows as pos[pi] in a third of the
    # time, count_nonzero is any() without its Python wrappers, and most steps
    # have no pair within range at all.
    n = pos.shape[0]
    d = pos.take(pairs.pi, axis=0)
    d -= bodies.take(pairs.pj, axis=0)
    l = np.hypot(d[:, 0], d[:, 1])
    near = l < pairs.R
    grad = np.zeros((n, 2))
    if not count_nonzero(near):
        return grad, np.zeros(n, dtype=bool), l
    inside = np.bincount(pairs.pi[near], minlength=n) > 0
    act = np.flatnonzero(near & (l > pairs.r))
    if act.size:
        # ∇_{x_i} V = dV/dl · (x_i − x_j)/l  (docs/paper-notes.md, "APF")
        la = l[act]
        coef = _dVdl_active(la, pairs.r[act], pairs.R[act]) / la
        terms = d[act] * coef[:, None]
        pi = pairs.pi[act]
        grad[:, 0] = np.bincount(pi, terms[:, 0], minlength=n)
        grad[:, 1] = np.bincount(pi, terms[:, 1], minlength=n)
    return grad, inside, l


# --- persistent excitation and Assumption 2 ---------------------------------


def excitation(t: float, p: ControlParams) -> float:
    """φ(t): `amplitude` while (t mod period) < duty·period, else 0 (rad/s)."""
    return p.amplitude if (t % p.period) < p.duty * p.period else 0.0


def freeze_step(
    state: FreezeState, inside: BoolArray, live: FloatArray, t: float, t_u: float
) -> tuple[FreezeState, FloatArray]:
    """Assumption 2: advance the freeze clock at time t (s).

    A robot that becomes inside holds the desired pose of time t; while inside,
    the held pose is refreshed at the first t with t − t_refresh ≥ t_u; on the
    step it is outside again it uses the live desired pose.

    Args:
        state: previous FreezeState (n robots).
        inside: (n,) in the avoidance region of some other body at t.
        live: (n, 3) live desired poses x_l + d_i at t.

    Returns:
        new state and the reference (n, 3) the control law tracks at t.
    """
    take = inside & (~state.frozen | (t - state.t_refresh >= t_u - _CLOCK_TOL))
    held = np.where(take[:, None], live, state.held)
    t_refresh = np.where(take, t, state.t_refresh)
    ref = np.where(inside[:, None], held, live)
    return FreezeState(frozen=inside.copy(), held=held, t_refresh=t_refresh), ref


# --- eq 18 with Assumption 3 ------------------------------------------------


@dataclass(frozen=True)
class ControlOutput:
    """Commands and the intermediate errors of one control step (n robots).

    v (n,) m/s, w (n,) rad/s, E (n, 2) corrected robot-frame error (m, eq 17),
    e_theta (n,) heading error (rad), ref (n, 3) tracked reference pose.
    """

    v: FloatArray
    w: FloatArray
    E: FloatArray
    e_theta: FloatArray
    ref: FloatArray


def control_law(
    pose: FloatArray,
    ref: FloatArray,
    grad: FloatArray,
    v_r: FloatArray,
    w_r: FloatArray,
    phi: float,
    p: ControlParams,
) -> ControlOutput:
    """Eq 18 on the corrected errors of eqs 8–17, then Assumption 3.

    Args:
        pose: (n, 3) robot poses [x, y, θ] (m, m, rad).
        ref: (n, 3) reference poses [x_d, y_d, θ_d].
        grad: (n, 2) summed APF gradient ŵ_i (1/m), from `repulsion`.
        v_r, w_r: (n,) feed-forward velocities (the leader's, or 0 when frozen).
        phi: φ(t) of the persistent excitation (rad/s).
    """
    th = pose[:, 2]
    c, s = np.cos(th), np.sin(th)
    # eq 8 with the corrected eq 11: P_i = p_i − ŵ_i, ŵ_i taken w.r.t. x_i
    D = ref - pose
    P = D[:, :2]
    P -= grad
    # eqs 9/14/17: E_i = Rot(−θ_i) P_i = [c P_x + s P_y, c P_y − s P_x], on
    # (n, 2) arrays: half the numpy calls of column by column, the same sums
    E = P * c[:, None]
    sP = P[:, ::-1] * s[:, None]
    sP *= _FLIP
    E += sP
    E_x, E_y = E[:, 0], E[:, 1]
    e_th = wrap_angle(D[:, 2])
    # eq 18 with h(t, E_y) = φ(t) tanh(E_y)
    v = v_r + p.c2 * E_x
    w = w_r + phi * np.tanh(E_y) + p.c1 * e_th
    # Assumption 3: |v| < v_t is replaced by S(v)·v_t, S(0) = +1
    slow = np.abs(v) < p.v_t
    if count_nonzero(slow):
        v = np.where(slow, np.where(v < 0.0, -p.v_t, p.v_t), v)
    if math.isfinite(p.v_max):
        v = np.clip(v, -p.v_max, p.v_max)
    if math.isfinite(p.w_max):
        w = np.clip(w, -p.w_max, p.w_max)
    return ControlOutput(v=v, w=w, E=E, e_theta=e_th, ref=ref)


def control_step(
    pose: FloatArray,
    live: FloatArray,
    v_l: float,
    w_l: float,
    grad: FloatArray,
    inside: BoolArray,
    state: FreezeState,
    t: float,
    p: ControlParams,
) -> tuple[ControlOutput, FreezeState]:
    """One full control step at time t for n robots: Assumption 2, then eq 18.

    Args:
        pose: (n, 3) current poses; live: (n, 3) live desired poses at t;
        v_l (m/s), w_l (rad/s): the leader's velocities at t;
        grad, inside: from `repulsion` on the poses of time t.
    """
    if count_nonzero(inside) or count_nonzero(state.frozen):
        state, ref = freeze_step(state, inside, live, t, p.t_u)
        v_r = np.where(state.frozen, 0.0, v_l)
        w_r = np.where(state.frozen, 0.0, w_l)
    else:  # nobody avoiding, now or a step ago: what freeze_step would give, cheaper
        ref, v_r, w_r = live.copy(), v_l, w_l
    out = control_law(pose, ref, grad, v_r, w_r, excitation(t, p), p)
    return out, state


def formation_step(
    pose: FloatArray,
    bodies: FloatArray,
    pairs: PairSet,
    live: FloatArray,
    v_l: float,
    w_l: float,
    state: FreezeState,
    t: float,
    p: ControlParams,
) -> tuple[ControlOutput, FreezeState, FloatArray, FloatArray]:
    """One step of the centralized loop for n robots at time t: the APF of
    `bodies` (robots first, then obstacles) on `pairs`, Assumption 2 and eq 18,
    then the bases' bound (kinematics.V_BOUND, as worldsim's). Returns the
    output, the new state and the bounded commands v, w.

    The reference simulator (zenform.law.simulate) and predict = "law"'s copy
    of the formation (zenform.law.reckoning.LawPredictor) both step by it."""
    grad, inside, _ = repulsion(pose[:, :2], bodies, pairs)
    out, state = control_step(pose, live, v_l, w_l, grad, inside, state, t, p)
    # a no-op for the paper's runs, which stay far below the bound; Σv² ≤ bound²
    # is the cheap check that no |v| exceeds it (clip leaves the values within it)
    v, w = out.v, out.w
    if np.dot(v, v) > V_BOUND**2 or np.dot(w, w) > W_BOUND**2:
        v, w = np.clip(v, -V_BOUND, V_BOUND), np.clip(w, -W_BOUND, W_BOUND)
    return out, state, v, w


# FreeStep skips its pair test only while every pair is this much (m) beyond its
# threshold: far above the rounding of positions of tens of metres (~1e-14 m)
_CLEAR_SLACK = 1e-6


class FreeStep:
    """`formation_step` in its most common case, for a loop that keeps its n
    poses in one buffer and updates them in place (the reference simulator):
    no pair within its body's R and no robot frozen, so Assumption 2 leaves the
    live reference and the leader's feed-forward in place and the APF adds
    nothing. The same operations on the same values as the general path, so
    the same bits (tests/test_simulate.py), in fewer numpy calls: every array
    is a buffer or a view made once, and the commands are computed as one
    (2, n) array. numpy's call overhead is what a step of 15 robots costs
    (docs/performance.md).

    Args:
        pose: (n, 3) the loop's pose buffer, read at every call.
        p: the law's parameters.
        cos_th, sin_th: (n,) where cos θ and sin θ of the poses are left (the
            integrator's inputs, kinematics.ArcStep).

    `__call__` leaves the commands in `v`, `w` (rows of `vw`, bounded as
    formation_step bounds them) and returns True; it returns False, computing
    no command, when some pair is within range: the caller then takes
    formation_step.

    dt (s), for a caller that integrates every step's commands and nothing
    else moves its poses (the reference loop): the pair test is then skipped
    while no pair can have come within range. After a test, the smallest gap
    beyond R·√_FAR is known; a step's commands close any pair by at most
    2·max|v|·dt, and max|v| ≤ √(Σv² + Σω²), which the bound's check computes
    anyway. So a skipped test is one that would have passed, and the steps
    are those without skipping, bit for bit (tests/test_simulate.py). A call
    that is not the step after the last one tests again.
    """

    def __init__(
        self,
        pose: FloatArray,
        p: ControlParams,
        cos_th: FloatArray,
        sin_th: FloatArray,
        dt: float | None = None,
    ) -> None:
        n = pose.shape[0]
        self._dt = dt
        self._clear = 0.0  # how far pairs can close before one could be in range, m
        self._next_t = math.nan  # the time of the step whose poses `_clear` is for
        self.tests = 0  # pair tests made (the others were skipped)
        self.p, self._pose, self._xy, self._th = p, pose, pose[:, :2], pose[:, 2]
        self.cos, self.sin = cos_th, sin_th
        self._cos2, self._sin2 = cos_th[:, None], sin_th[:, None]
        self.vw = np.empty((2, n))
        self.v, self.w = self.vw[0], self.vw[1]
        self._flat = self.vw.reshape(-1)
        self._pairs: PairSet | None = None
        self._bodies: FloatArray | None = None
        self._D = np.empty((n, 3))
        self._P, self._P_rev, self._D_th = self._D[:, :2], self._D[:, 1::-1], self._D[:, 2]
        # E as (n, 2) and its transpose (2, n): rows E_x, tanh(E_y) times [c2, φ]
        self._E, self._sP = np.empty((n, 2)), np.empty((n, 2))
        self._E_T, self._E_x, self._E_y = self._E.T, self._E[:, 0], self._E[:, 1]
        self._sP_x, self._sP_y = self._sP[:, 0], self._sP[:, 1]  # s P_y, s P_x
        self._e_th, self._tmp = np.empty(n), np.empty(n)
        self._slow = np.empty(n, dtype=bool)
        self._ff = np.empty((2, 1))  # the feed-forward [v_l, w_l] of this step
        self._gain: dict[float, FloatArray] = {}  # [c2, φ] per value of φ(t)
        # the constants as 0-d arrays: numpy converts a Python float operand on
        # every call, the same value each time
        self._pi, self._two_pi = np.array(np.pi), np.array(2.0 * np.pi)
        self._c1, self._v_t = np.array(p.c1), np.array(p.v_t)

    def _prepare(self, bodies: FloatArray, pairs: PairSet) -> None:
        """Buffers for a pair set (a neighbour list changes now and then) and
        views of the bodies' array. Every pair is tested against R²·_FAR
        (see repulsion1): beyond it, hypot's l < R cannot hold."""
        n, n_bodies = self._xy.shape[0], bodies.shape[0]
        self._pairs, self._bodies = pairs, bodies
        far = pairs.R * pairs.R * _FAR
        if pairs.pi.shape[0] == n * (n_bodies - 1):  # every pair (dense): broadcast
            self._far = np.full((n, n_bodies), -1.0)  # a robot and itself: "far"
            self._far[pairs.pi, pairs.pj] = far
            self._d = np.empty((n, n_bodies, 2))
            self._xy3, self._bodies3 = self._xy[:, None, :], bodies[None, :, :]
        else:
            self._far, self._d = far, np.empty((pairs.pi.shape[0], 2))
            self._xy3 = self._bodies3 = None
            self._d_j = np.empty_like(self._d)
        self._d_x, self._d_y = self._d[..., 0], self._d[..., 1]
        self._l2 = np.empty(np.shape(self._far))
        self._beyond = np.empty(np.shape(self._far), dtype=bool)
        # each pair's threshold as a distance (a robot and itself: never near)
        far_ = np.asarray(self._far)
        self._root_far = np.sqrt(far_, where=far_ > 0.0, out=np.full(far_.shape, -np.inf))
        self._clear = 0.0

    def __call__(
        self, bodies: FloatArray, pairs: PairSet, live: FloatArray, v_l: float, w_l: float, t: float
    ) -> bool:
        # every ufunc's out given by position: as a keyword it costs numpy some
        # 90 ns more a call, 8 % of this step (docs/performance.md, "a cheaper loop")
        p = self.p
        if pairs is not self._pairs or bodies is not self._bodies:
            self._prepare(bodies, pairs)
        # repulsion's early return (nothing within R), decided without hypot: a
        # pair beyond R²·_FAR is beyond R; any other sends the step to
        # formation_step, which takes hypot's word
        dt = self._dt
        # skipped only at the step after the last call, with room left
        skip = dt is not None and self._clear > _CLEAR_SLACK and abs(t - self._next_t) <= 0.5 * dt
        if not skip:
            self.tests += 1
            d = self._d
            if self._xy3 is not None:
                np.subtract(self._xy3, self._bodies3, d)
            else:
                self._xy.take(pairs.pi, axis=0, out=d)
                bodies.take(pairs.pj, axis=0, out=self._d_j)
                np.subtract(d, self._d_j, d)
            np.multiply(d, d, d)
            np.add(self._d_x, self._d_y, self._l2)
            np.greater(self._l2, self._far, self._beyond)
            if count_nonzero(self._beyond) != self._beyond.size:
                self._clear = 0.0
                return False
            if dt is not None:  # the smallest gap beyond a threshold
                np.sqrt(self._l2, self._l2)
                np.subtract(self._l2, self._root_far, self._l2)
                self._clear = float(self._l2.min())
        np.cos(self._th, self.cos)
        np.sin(self._th, self.sin)
        # control_law with ref = live, ŵ = 0 (P − 0 is P), v_r = v_l, w_r = w_l
        np.subtract(live, self._pose, self._D)
        # eqs 9/14/17: E = [c P_x + s P_y, c P_y − s P_x] (control_law's sums)
        np.multiply(self._P, self._cos2, self._E)
        np.multiply(self._P_rev, self._sin2, self._sP)
        np.add(self._E_x, self._sP_x, self._E_x)
        np.subtract(self._E_y, self._sP_y, self._E_y)
        e_th, v, w, tmp, vw = self._e_th, self.v, self.w, self._tmp, self.vw
        np.subtract(self._pi, self._D_th, e_th)  # wrap_angle
        np.mod(e_th, self._two_pi, e_th)
        np.subtract(self._pi, e_th, e_th)
        # eq 18: v = v_l + c2 E_x, ω = (w_l + φ tanh E_y) + c1 e_θ, in that order
        phi = excitation(t, p)
        gain = self._gain.get(phi)
        if gain is None:
            gain = self._gain[phi] = np.array([[p.c2], [phi]])
        np.tanh(self._E_y, self._E_y)
        np.multiply(gain, self._E_T, vw)
        self._ff[0, 0], self._ff[1, 0] = v_l, w_l
        np.add(self._ff, vw, vw)
        np.multiply(self._c1, e_th, tmp)
        np.add(w, tmp, w)
        np.abs(v, tmp)  # Assumption 3
        np.less(tmp, self._v_t, self._slow)
        if count_nonzero(self._slow):
            v[self._slow] = np.where(v[self._slow] < 0.0, -p.v_t, p.v_t)
        if math.isfinite(p.v_max):
            np.clip(v, -p.v_max, p.v_max, v)
        if math.isfinite(p.w_max):
            np.clip(w, -p.w_max, p.w_max, w)
        # the bases' bound: Σv² + Σω² within it leaves both as they are, and a clip
        # beyond it changes only what exceeds (formation_step's check, one call)
        sq = float(np.dot(self._flat, self._flat))
        if sq > min(V_BOUND, W_BOUND) ** 2:
            np.clip(v, -V_BOUND, V_BOUND, v)
            np.clip(w, -W_BOUND, W_BOUND, w)
        if dt is not None:  # two robots close by at most |v_i|·dt + |v_j|·dt
            self._clear -= 2.0 * math.sqrt(sq) * dt * (1.0 + 1e-9)
            self._next_t = t + dt
        return True


__all__ = [
    "ControlOutput",
    "ControlParams",
    "FreeStep",
    "FreezeState",
    "PairSet",
    "apf_B",
    "apf_V",
    "apf_dVdl",
    "control_law",
    "control_step",
    "excitation",
    "formation_step",
    "freeze_step",
    "repulsion",
]


# === The scalar path: ONE controlled robot (n = 1) in plain floats ===========
#
# What a distributed agent runs at every tick. The same equations as the
# vectorised functions above, written operation for operation in the same
# order (sums in body order, as `repulsion`'s bincount adds them) on Python
# floats, so that no array is built per tick: numpy's per-call overhead on
# arrays of one robot was most of an agent's control step (docs/performance.md,
# "The agent's tick"). The transcendental functions are numpy's own, called on
# floats: `math` (the C library) and numpy's SIMD kernels may round exp, expm1,
# hypot and tanh differently in the last bit (seen on AVX-512), and one bit a
# step grew to 7e-9 m over the paper's 250 s; with numpy's, the two paths are
# bit for bit (tests/test_control_scalar.py), so lockstep equals the reference.


Body1 = tuple[float, float, float, float]  # x_j, y_j (m), r_j, R_j (m)

# repulsion1's cheap test of "beyond R": d² > R² · _FAR cannot hold when
# hypot(d) < R, whose rounding errors are ~1e-16 relative
_FAR = 1.0 + 1e-9

# numpy's ufuncs on one float each (the vectorised path's rounding), as floats
_ufuncs = (np.exp, np.expm1, np.hypot, np.tanh, np.cos, np.sin)
_exp, _expm1, _hypot, _tanh, _cos, _sin = ((lambda f: lambda *a: float(f(*a)))(u) for u in _ufuncs)


class FreezeState1(NamedTuple):
    """Assumption 2 state of one robot: FreezeState with n = 1, as floats.

    frozen: reference currently held; held: the held desired pose
    (x, y, θ); t_refresh: time (s) the held pose was last taken.
    """

    frozen: bool = False
    held: tuple[float, float, float] = (0.0, 0.0, 0.0)
    t_refresh: float = -math.inf


class ControlOutput1(NamedTuple):
    """ControlOutput of one robot: v (m/s), w (rad/s), E = (E_x, E_y) (m, eq 17),
    e_theta (rad), ref = (x_d, y_d, θ_d) the tracked reference pose."""

    v: float
    w: float
    E_x: float
    E_y: float
    e_theta: float
    ref: tuple[float, float, float]


def _wrap_angle1(a: float) -> float:
    """kinematics.wrap_angle of one float: (−π, π], Python's % is np.mod's rule."""
    return math.pi - (math.pi - a) % (2.0 * math.pi)


def repulsion1(x: float, y: float, bodies: Iterable[Body1]) -> tuple[float, float, bool]:
    """`repulsion` for one robot at (x, y) (m): ŵ = Σ_j ∇_x V_j (eq 8).

    bodies: (x_j, y_j, r_j, R_j) in the order of the vectorised PairSet
    (by body index), each one pair. Returns the gradient (g_x, g_y) (1/m)
    and inside: some l_j < R_j (Assumption 2's avoidance region).
    """
    g_x = g_y = 0.0
    inside = False
    for b_x, b_y, r, R in bodies:
        d_x, d_y = x - b_x, y - b_y
        # most bodies are far: skip numpy's hypot for them (a call on a float
        # costs a microsecond, most of this loop). The bound is loose enough
        # that hypot's l < R implies it (both round within an ulp or two), so
        # what is skipped is exactly what the test below would skip
        if d_x * d_x + d_y * d_y > R * R * _FAR:
            continue
        l = _hypot(d_x, d_y)
        if l < R:
            inside = True
            if l > r:
                # eqs 6–7: dV/dl as `_dVdl_active`, then ∇_x V = dV/dl · d/l
                a = l - R
                z = (l - r) / a
                em1 = _expm1(z)
                coef = _exp(z) * (r - R) / (a * a * em1 * em1) / l
                g_x += coef * d_x
                g_y += coef * d_y
    return g_x, g_y, inside


def freeze_step1(
    state: FreezeState1,
    inside: bool,
    live: tuple[float, float, float],
    t: float,
    t_u: float,
) -> tuple[FreezeState1, tuple[float, float, float]]:
    """`freeze_step` (Assumption 2) for one robot; returns the new state and
    the reference the law tracks at t."""
    if not inside:
        return FreezeState1(False, state.held, state.t_refresh), live
    if not state.frozen or t - state.t_refresh >= t_u - _CLOCK_TOL:
        return FreezeState1(True, live, t), live
    return FreezeState1(True, state.held, state.t_refresh), state.held


def control_law1(
    pose: tuple[float, float, float],
    ref: tuple[float, float, float],
    g_x: float,
    g_y: float,
    v_r: float,
    w_r: float,
    phi: float,
    p: ControlParams,
) -> ControlOutput1:
    """`control_law` for one robot: eq 18 on the corrected eqs 8–17, then
    Assumption 3 and the optional saturation."""
    x, y, th = pose
    c, s = _cos(th), _sin(th)
    # eq 8 with the corrected eq 11: P = p − ŵ
    P_x = ref[0] - x - g_x
    P_y = ref[1] - y - g_y
    # eqs 9/14/17: E = Rot(−θ) P
    E_x = c * P_x + s * P_y
    E_y = -s * P_x + c * P_y
    e_th = _wrap_angle1(ref[2] - th)
    # eq 18 with h(t, E_y) = φ(t) tanh(E_y)
    v = v_r + p.c2 * E_x
    w = w_r + phi * _tanh(E_y) + p.c1 * e_th
    # Assumption 3: |v| < v_t is replaced by S(v)·v_t, S(0) = +1
    if abs(v) < p.v_t:
        v = -p.v_t if v < 0.0 else p.v_t
    if math.isfinite(p.v_max):
        v = min(max(v, -p.v_max), p.v_max)
    if math.isfinite(p.w_max):
        w = min(max(w, -p.w_max), p.w_max)
    return ControlOutput1(v, w, E_x, E_y, e_th, ref)


def control_step1(
    pose: tuple[float, float, float],
    live: tuple[float, float, float],
    v_l: float,
    w_l: float,
    g_x: float,
    g_y: float,
    inside: bool,
    state: FreezeState1,
    t: float,
    p: ControlParams,
) -> tuple[ControlOutput1, FreezeState1]:
    """`control_step` for one robot: Assumption 2, then eq 18.

    pose, live: (x, y, θ) the robot's pose and its live desired pose at t;
    v_l, w_l: the leader's velocities; g_x, g_y, inside: from `repulsion1`.
    """
    state, ref = freeze_step1(state, inside, live, t, p.t_u)
    v_r, w_r = (0.0, 0.0) if state.frozen else (v_l, w_l)
    return control_law1(pose, ref, g_x, g_y, v_r, w_r, excitation(t, p), p), state


__all__ += [
    "Body1",
    "ControlOutput1",
    "FreezeState1",
    "control_law1",
    "control_step1",
    "freeze_step1",
    "repulsion1",
]
