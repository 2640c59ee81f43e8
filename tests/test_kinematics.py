import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zenform.law.kinematics import integrate_unicycle, wrap_angle
from zenform.law.leader import LeaderPlan, Segment


def rk4(pose: np.ndarray, v: float, w: float, dt: float, n: int) -> np.ndarray:
    def f(q: np.ndarray) -> np.ndarray:
        return np.array([v * np.cos(q[2]), v * np.sin(q[2]), w])

    q, h = pose.astype(float).copy(), dt / n
    for _ in range(n):
        k1 = f(q)
        k2 = f(q + 0.5 * h * k1)
        k3 = f(q + 0.5 * h * k2)
        k4 = f(q + h * k3)
        q = q + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return q


@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(-10, 10),
    y=st.floats(-10, 10),
    th=st.floats(-3.1, 3.1),
    v=st.floats(-3, 3),
    w=st.one_of(st.floats(-2, 2), st.just(0.0), st.floats(-1e-10, 1e-10)),
    dt=st.floats(0.001, 1.0),
)
def test_exact_arc_matches_fine_rk4(x, y, th, v, w, dt):
    q0 = np.array([x, y, th])
    exact = integrate_unicycle(q0, v, w, dt)
    ref = rk4(q0, v, w, dt, 400)
    assert np.allclose(exact[:2], ref[:2], atol=1e-9)
    assert abs(wrap_angle(exact[2] - ref[2])) < 1e-9


def test_quarter_circle_lands_where_geometry_says():
    # v = 0.2, w = 0.05 → radius 4 m; a quarter turn from the origin heading +x
    q = integrate_unicycle(np.zeros(3), 0.2, 0.05, np.pi / 2 / 0.05)
    assert np.allclose(q, [4.0, 4.0, np.pi / 2], atol=1e-12)


def test_zero_order_hold_composes():
    # holding (v, w) for 2·dt equals two holds of dt: the closed form is exact
    q0 = np.array([1.0, -2.0, 0.3])
    once = integrate_unicycle(q0, 0.7, 0.4, 0.2)
    twice = integrate_unicycle(integrate_unicycle(q0, 0.7, 0.4, 0.1), 0.7, 0.4, 0.1)
    assert np.allclose(once, twice, atol=1e-14)


def test_vectorised_over_robots_and_shape_checked():
    poses = np.array([[0, 0, 0], [1, 1, np.pi / 2]], dtype=float)
    out = integrate_unicycle(poses, np.array([1.0, 2.0]), np.array([0.0, 0.0]), 0.5)
    assert np.allclose(out[:, :2], [[0.5, 0.0], [1.0, 2.0]])
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        integrate_unicycle(np.zeros((2, 2)), 1.0, 0.0, 0.1)


def test_wrap_angle_range():
    a = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi + 1e-3, 0.0, 7.0])
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))
    assert w[0] == np.pi and w[1] == np.pi


def test_leader_closed_form_equals_stepping():
    plan = LeaderPlan(
        pose=(0.0, 0.0, 0.0),
        segments=(Segment(6.0, 0.2, 0.0), Segment(3.14, 0.2, 0.05), Segment(1.0, 0.2, 0.0)),
    )
    dt = 0.01
    t = np.arange(1500) * dt
    pose, v, w = plan.states(t)
    q = np.zeros(3)
    for k in range(1499):
        q = integrate_unicycle(q, v[k], w[k], dt)
    # the stepped pose lags where a segment boundary falls inside a step; the
    # boundaries here fall on steps, so both agree to float noise
    assert np.allclose(q, pose[-1], atol=1e-9)
    assert v[0] == 0.2 and w[700] == 0.05 and w[-1] == 0.0  # last segment holds on
