import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zenform.law.control import (
    ControlParams,
    FreezeState,
    PairSet,
    apf_B,
    apf_dVdl,
    apf_V,
    control_law,
    control_step,
    excitation,
    freeze_step,
    repulsion,
)

r, R = 0.3, 1.2
P = ControlParams()


def one_body(pos, body, br=r, bR=R):
    pairs = PairSet.build(np.array([0]), np.array([0]), np.array([br]), np.array([bR]))
    return repulsion(np.atleast_2d(pos).astype(float), np.atleast_2d(body).astype(float), pairs)


# --- APF (eqs 6, 7) ---


def test_apf_limits():
    assert apf_B(np.array([r]), r, R)[0] == 1.0  # e^0 at the collision border
    assert apf_V(np.array([r]), r, R)[0] == np.inf
    near = apf_V(np.array([r + 1e-6, r + 1e-4, r + 1e-2]), r, R)
    assert np.all(np.diff(near) < 0) and near[0] > 1e5  # V → ∞ as l → r⁺
    assert apf_V(np.array([R, R + 1, 5.0]), r, R).tolist() == [0.0, 0.0, 0.0]
    assert apf_V(np.array([R - 1e-9]), r, R)[0] < 1e-12  # continuous at R
    # inside the collision region the paper sets B = 0: no repulsion there
    assert apf_B(np.array([0.1]), r, R)[0] == 0.0 and apf_dVdl(np.array([0.1]), r, R)[0] == 0.0


def test_dVdl_matches_finite_differences():
    l = np.linspace(r + 0.01, R - 0.01, 200)
    h = 1e-7
    fd = (apf_V(l + h, r, R) - apf_V(l - h, r, R)) / (2 * h)
    an = apf_dVdl(l, r, R)
    assert np.all(an < 0)
    assert np.allclose(an, fd, rtol=1e-5, atol=1e-9)


def test_gradient_matches_finite_differences_in_the_plane():
    rng = np.random.default_rng(0)
    bodies = np.array([[0.0, 0.0], [1.5, 0.4], [0.6, 1.1]])
    br, bR = np.array([0.3, 0.2, 0.3]), np.array([1.2, 1.0, 1.5])
    pairs = PairSet.build(np.zeros(3, int), np.arange(3), br, bR)

    def total_V(p):
        l = np.hypot(*(p - bodies).T)
        return float(np.sum(apf_V(l, br, bR)))

    checked = 0
    for _ in range(200):
        p = rng.uniform([-0.5, -0.5], [2.0, 2.0])
        l = np.hypot(*(p - bodies).T)
        if np.any(l < br + 0.05):
            continue
        g, inside, _ = repulsion(p[None], bodies, pairs)
        h = 1e-7
        fd = [
            (total_V(p + e) - total_V(p - e)) / (2 * h)
            for e in (np.array([h, 0]), np.array([0, h]))
        ]
        assert np.allclose(g[0], fd, rtol=1e-5, atol=1e-8)
        assert inside[0] == bool(np.any(l < bR))
        checked += 1
    assert checked > 100


@settings(max_examples=500, deadline=None)
@given(px=st.floats(-2, 2), py=st.floats(-2, 2), bx=st.floats(-2, 2), by=st.floats(-2, 2))
def test_gradient_points_toward_the_body_inside_the_range_only(px, py, bx, by):
    g, inside, l = one_body([px, py], [bx, by])
    dist = l[0]
    to_body = np.array([bx - px, by - py])
    if r < dist < R:
        assert inside[0]
        if dist > R - 0.05:  # e^((l−r)/(l−R)) underflows: the APF is flat at R
            assert np.dot(g[0], to_body) >= 0
            return
        # parallel to the line of centres and pointing at the body
        assert np.dot(g[0], to_body) > 0
        assert (
            abs(g[0, 0] * to_body[1] - g[0, 1] * to_body[0]) <= 1e-9 * np.linalg.norm(g[0]) * dist
        )
    else:
        assert np.all(g[0] == 0.0)
        assert inside[0] == (dist < R)


# --- frames and the sign of the avoidance (docs/paper-notes.md) ---


def test_robot_frame_transform():
    # no APF, no feed-forward: E = Rot(−θ)·p
    pose = np.array([[0.0, 0.0, np.pi / 2]])
    out = control_law(
        pose, np.array([[1.0, 0.0, np.pi / 2]]), np.zeros((1, 2)), np.zeros(1), np.zeros(1), 0.0, P
    )
    assert np.allclose(out.E, [[0.0, -1.0]])
    pose = np.array([[1.0, 2.0, 0.3]])
    ref = np.array([[2.0, 3.0, 0.3]])
    out = control_law(pose, ref, np.zeros((1, 2)), np.zeros(1), np.zeros(1), 0.0, P)
    c, s = np.cos(0.3), np.sin(0.3)
    assert np.allclose(out.E[0], [c * 1 + s * 1, -s * 1 + c * 1])
    assert np.isclose(out.v[0], P.c2 * out.E[0, 0])


def test_heading_at_an_obstacle_brakes():
    pose = np.array([[0.0, 0.0, 0.0]])
    ref = np.array([[3.0, 0.0, 0.0]])  # goal straight ahead, beyond the obstacle
    free = control_law(pose, ref, np.zeros((1, 2)), np.full(1, 0.2), np.zeros(1), 0.5, P)
    g, _, _ = one_body(pose[0, :2], [0.7, 0.0])
    blocked = control_law(pose, ref, g, np.full(1, 0.2), np.zeros(1), 0.5, P)
    assert blocked.v[0] < free.v[0]
    assert blocked.v[0] < 0  # close enough that it backs away


def test_obstacle_on_the_left_turns_right():
    pose = np.array([[0.0, 0.0, 0.0]])
    ref = np.array([[3.0, 0.0, 0.0]])
    g, _, _ = one_body(pose[0, :2], [0.0, 0.7])  # +y is the robot's left at θ = 0
    out = control_law(pose, ref, g, np.full(1, 0.2), np.zeros(1), 0.5, P)
    assert out.E[0, 1] < 0 and out.w[0] < 0  # ω < 0: clockwise, to the right
    g, _, _ = one_body(pose[0, :2], [0.0, -0.7])
    out = control_law(pose, ref, g, np.full(1, 0.2), np.zeros(1), 0.5, P)
    assert out.w[0] > 0


# --- Assumption 3 ---


@pytest.mark.parametrize(
    ("v_in", "v_out"), [(0.005, 0.01), (-0.005, -0.01), (0.0, 0.01), (0.5, 0.5), (-0.5, -0.5)]
)
def test_minimum_speed(v_in, v_out):
    pose = np.zeros((1, 3))
    out = control_law(
        pose, np.zeros((1, 3)), np.zeros((1, 2)), np.array([v_in]), np.zeros(1), 0.0, P
    )
    assert out.v[0] == pytest.approx(v_out)


def test_saturation_is_optional():
    p = ControlParams(v_max=1.0, w_max=0.5)
    out = control_law(
        np.zeros((1, 3)),
        np.array([[100.0, 100.0, 3.0]]),
        np.zeros((1, 2)),
        np.zeros(1),
        np.zeros(1),
        0.5,
        p,
    )
    assert out.v[0] == 1.0 and out.w[0] == 0.5
    out = control_law(
        np.zeros((1, 3)),
        np.array([[100.0, 0.0, 0.0]]),
        np.zeros((1, 2)),
        np.zeros(1),
        np.zeros(1),
        0.5,
        P,
    )
    assert out.v[0] == pytest.approx(50.0)


# --- persistent excitation and Assumption 2 ---


def test_excitation_pulse():
    on = [excitation(t, P) for t in (0.0, 1.0, 3.19, 4.0, 7.1)]
    off = [excitation(t, P) for t in (3.2, 3.5, 3.99, 7.3)]
    assert on == [0.5] * 5 and off == [0.0] * 4


def test_freeze_refresh_unfreeze_sequence():
    dt, t_u = 0.1, 1.0
    inside = [False] * 3 + [True] * 25 + [False] * 3
    s = FreezeState.initial(1)
    refs, frozen = [], []
    for k, ins in enumerate(inside):
        t = k * dt
        live = np.array([[t, 2 * t, 0.1 * t]])  # a moving desired pose
        s, ref = freeze_step(s, np.array([ins]), live, t, t_u)
        refs.append(ref[0].copy())
        frozen.append(bool(s.frozen[0]))
    refs = np.array(refs)
    assert frozen == inside
    t = np.arange(len(inside)) * dt
    # outside: the live pose
    assert np.allclose(refs[:3, 0], t[:3]) and np.allclose(refs[-3:, 0], t[-3:])
    # entering at k=3 holds the pose of t=0.3, refreshed at t=1.3, 2.3 (every t_u)
    held_x = refs[3:28, 0]
    assert np.allclose(held_x[:10], 0.3) and np.allclose(held_x[10:20], 1.3)
    assert np.allclose(held_x[20:], 2.3)
    assert np.allclose(refs[3:28, 1], 2 * held_x)  # the whole pose is held


def test_frozen_robot_gets_no_feed_forward():
    s = FreezeState.initial(2)
    pose = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    out, s = control_step(
        pose, pose.copy(), 0.2, 0.05, np.zeros((2, 2)), np.array([True, False]), s, 3.5, P
    )  # φ(3.5) = 0
    assert out.v[0] == pytest.approx(P.v_t) and out.w[0] == 0.0  # only Assumption 3 acts
    assert out.v[1] == pytest.approx(0.2) and out.w[1] == pytest.approx(0.05)
