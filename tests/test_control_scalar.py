"""The scalar n = 1 path of zenform.law.control against the vectorised one.

The agent runs the scalar path; the reference simulator the vectorised one.
They must give the same command bit for bit: the scalar path does the same
operations in the same order and takes its transcendental functions from
numpy (whose SIMD kernels may round differently from `math`), so lockstep
runs equal the reference simulator however long they run.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zenform.law.control import (
    ControlParams,
    FreezeState,
    FreezeState1,
    PairSet,
    apf_dVdl,
    control_step,
    control_step1,
    repulsion,
    repulsion1,
)
from zenform.law.kinematics import integrate_unicycle, wrap_angle


def close(a: float, b: float, scale: float = 1.0) -> bool:
    """Bit for bit (scale is kept for the callers: no tolerance is needed)."""
    return a == b or (math.isnan(a) and math.isnan(b))


coord = st.floats(-5.0, 5.0)
radius = st.floats(0.05, 0.5)
body = st.tuples(coord, coord, radius, st.floats(0.1, 2.0)).map(
    lambda b: (b[0], b[1], b[2], b[2] + b[3])  # R > r
)


def vectorised_repulsion(x, y, bodies):
    b = np.array(bodies, dtype=float).reshape(-1, 4)
    m = b.shape[0]
    pairs = PairSet.build(np.zeros(m, np.intp), np.arange(m), b[:, 2], b[:, 3])
    g, inside, dist = repulsion(np.array([[x, y]]), b[:, :2], pairs)
    # the sum's scale, against which rounding is measured: Σ_j |∇V_j| times the
    # condition of ∇V_j in l_j (a last-bit difference of hypot's l_j is
    # amplified by l/(l − r) near r and l/(R − l) near R)
    act = (dist > pairs.r) & (dist < pairs.R)
    d, r_, R_ = dist[act], pairs.r[act], pairs.R[act]
    cond = 1.0 + d / (d - r_) + d / (R_ - d)
    scale = float(np.sum(np.abs(apf_dVdl(d, r_, R_)) * cond))
    return g[0], bool(inside[0]), scale


@settings(max_examples=2000, deadline=None)
@given(x=coord, y=coord, bodies=st.lists(body, max_size=25))
def test_repulsion1_equals_repulsion(x, y, bodies):
    g_x, g_y, inside = repulsion1(x, y, bodies)
    g, v_inside, scale = vectorised_repulsion(x, y, bodies)
    assert inside == v_inside
    assert close(g_x, g[0], scale) and close(g_y, g[1], scale)


def test_repulsion1_near_bodies():
    """Bodies close to r (steep gradients), at l < r (no force, but inside),
    beyond R (nothing), and none at all."""
    rng = np.random.default_rng(7)
    kinds = {"active": 0, "collision": 0, "outside": 0}
    for _ in range(3000):
        x, y = rng.uniform(-1, 1, 2)
        bodies = []
        for _ in range(rng.integers(0, 20)):
            r = rng.uniform(0.1, 0.4)
            R = r + rng.uniform(0.2, 1.5)
            dist = rng.choice([r + rng.uniform(1e-9, 1e-3), rng.uniform(0, r), rng.uniform(r, R)])
            dist = dist if rng.random() < 0.9 else R + rng.uniform(0, 1)
            a = rng.uniform(-np.pi, np.pi)
            bodies.append((x + dist * np.cos(a), y + dist * np.sin(a), r, R))
            kinds["active" if r < dist < R else "collision" if dist <= r else "outside"] += 1
        g_x, g_y, inside = repulsion1(float(x), float(y), bodies)
        g, v_inside, scale = vectorised_repulsion(float(x), float(y), bodies)
        assert inside == v_inside
        assert close(g_x, g[0], scale) and close(g_y, g[1], scale)
    assert min(kinds.values()) > 1000


def test_repulsion1_at_the_edge_of_range():
    """Bodies a few ulps either side of R: repulsion1's cheap squared-distance
    skip must never skip a body that hypot puts inside R."""
    rng = np.random.default_rng(11)
    kinds = {"inside": 0, "outside": 0}
    for _ in range(4000):
        x, y = (float(c) for c in rng.uniform(-5, 5, 2))
        r = float(rng.uniform(0.1, 0.4))
        R = r + float(rng.uniform(0.2, 1.5))
        a = float(rng.uniform(-np.pi, np.pi))
        dist = R * (1.0 + float(rng.integers(-8, 9)) * 2.0**-52)
        body = (x + dist * math.cos(a), y + dist * math.sin(a), r, R)
        g_x, g_y, inside = repulsion1(x, y, [body])
        g, v_inside, scale = vectorised_repulsion(x, y, [body])
        assert inside == v_inside
        assert close(g_x, g[0], scale) and close(g_y, g[1], scale)
        kinds["inside" if inside else "outside"] += 1
    assert min(kinds.values()) > 1000


angle = st.floats(-10.0, 10.0)
pose3 = st.tuples(coord, coord, angle)
params = st.builds(
    ControlParams,
    c1=st.floats(0.0, 2.0),
    c2=st.floats(0.0, 2.0),
    t_u=st.sampled_from([0.5, 1.0, 2.0]),
    v_t=st.sampled_from([0.0, 0.01, 0.5, 3.0]),  # 3 m/s: Assumption 3 nearly always acts
    amplitude=st.floats(0.0, 1.0),
    duty=st.floats(0.0, 1.0),
    v_max=st.sampled_from([math.inf, 0.05, 0.3, 2.0]),
    w_max=st.sampled_from([math.inf, 0.05, 0.3, 2.0]),
)


@st.composite
def freeze_states(draw, t):
    frozen = draw(st.booleans())
    # refreshed just before, at or after t − t_u (the refresh boundary), or long ago
    ago = draw(st.sampled_from([0.0, 0.3, 0.999999999, 1.0, 1.0 + 1e-12, 2.0, math.inf]))
    held = draw(pose3)
    return frozen, held, t - ago


@settings(max_examples=3000, deadline=None)
@given(
    pose=pose3,
    live=pose3,
    v_l=st.floats(-1.0, 1.0),
    w_l=st.floats(-0.5, 0.5),
    g=st.tuples(st.floats(-50.0, 50.0), st.floats(-50.0, 50.0)),
    inside=st.booleans(),
    t=st.floats(0.0, 300.0),
    p=params,
    data=st.data(),
)
def test_control_step1_equals_control_step(pose, live, v_l, w_l, g, inside, t, p, data):
    frozen, held, t_refresh = data.draw(freeze_states(t))
    out1, s1 = control_step1(
        pose, live, v_l, w_l, g[0], g[1], inside, FreezeState1(frozen, held, t_refresh), t, p
    )
    state = FreezeState(
        frozen=np.array([frozen]), held=np.array([held]), t_refresh=np.array([t_refresh])
    )
    out, s = control_step(
        np.array([pose]), np.array([live]), v_l, w_l, np.array([g]), np.array([inside]), state, t, p
    )
    # Assumption 2's decisions are exact: the same comparisons of the same floats
    assert s1.frozen == bool(s.frozen[0])
    assert s1.t_refresh == s.t_refresh[0] or (math.isinf(s1.t_refresh) and s1.t_refresh < 0)
    assert s1.held == tuple(s.held[0]) and out1.ref == tuple(out.ref[0])
    assert close(out1.E_x, out.E[0, 0], 50.0) and close(out1.E_y, out.E[0, 1], 50.0)
    assert close(out1.e_theta, out.e_theta[0])
    assert close(out1.v, out.v[0], 50.0) and close(out1.w, out.w[0], 50.0)
    # the min-speed rule and the saturation hold on the scalar path too
    assert abs(out1.v) >= min(p.v_t, p.v_max) - 1e-15
    assert abs(out1.v) <= p.v_max and abs(out1.w) <= p.w_max


@pytest.mark.parametrize("a", [0.0, math.pi, -math.pi, 3 * math.pi, 1e-300, -7.5, 123.456])
def test_wrap_angle_is_the_same(a):
    from zenform.law.control import _wrap_angle1

    assert _wrap_angle1(a) == float(wrap_angle(a))


def test_closed_loop_one_robot_equals_vectorised():
    """One robot driven through a field of bodies for 4000 steps by each path:
    freeze, refresh, release, Assumption 3 and saturation all happen."""
    p = ControlParams(v_max=1.0, w_max=2.0)
    rng = np.random.default_rng(3)
    bodies = [(float(bx), float(by), 0.3, 1.2) for bx, by in rng.uniform(-4, 0, (8, 2))]
    b = np.array(bodies)
    m = len(bodies)
    pairs = PairSet.build(np.zeros(m, np.intp), np.arange(m), b[:, 2], b[:, 3])
    dt = 0.01
    pose = np.array([[-5.0, -2.0, 0.3]])
    pose1 = (-5.0, -2.0, 0.3)
    state, state1 = FreezeState.initial(1), FreezeState1()
    seen = {"frozen": 0, "refresh": 0, "slow": 0, "sat": 0}
    err = 0.0
    for k in range(4000):
        t = k * dt
        leader = (0.2 * t - 4.0, 0.5 * math.sin(0.05 * t), 0.0)
        live = (leader[0] + 1.0, leader[1] - 1.0, leader[2])
        g, inside, _ = repulsion(pose[:, :2], b[:, :2], pairs)
        out, state = control_step(pose, np.array([live]), 0.2, 0.0, g, inside, state, t, p)
        g_x, g_y, ins1 = repulsion1(pose1[0], pose1[1], bodies)
        before = state1.t_refresh
        out1, state1 = control_step1(pose1, live, 0.2, 0.0, g_x, g_y, ins1, state1, t, p)
        assert ins1 == bool(inside[0]) and state1.frozen == bool(state.frozen[0])
        seen["frozen"] += state1.frozen
        seen["refresh"] += state1.frozen and state1.t_refresh != before
        seen["slow"] += abs(out1.v) == p.v_t
        seen["sat"] += abs(out1.v) == p.v_max or abs(out1.w) == p.w_max
        err = max(err, abs(out1.v - out.v[0]), abs(out1.w - out.w[0]))
        pose = integrate_unicycle(pose, out.v, out.w, dt)
        pose1 = tuple(integrate_unicycle(np.array([pose1]), out1.v, out1.w, dt)[0].tolist())
        err = max(err, float(np.abs(np.array(pose1) - pose[0]).max()))
    assert err <= 1e-9
    assert all(v > 0 for v in seen.values()), seen
