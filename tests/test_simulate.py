import numpy as np
import pytest

from tests.conftest import SCENARIOS, small_raw
from zenform.config.scenario import load_scenario, parse_scenario
from zenform.law.simulate import Trajectory, simulate
from zenform.outputs.metrics import compute_metrics, position_error


def test_free_formation_converges():
    sc = parse_scenario(small_raw(n=4, duration=120.0, dt=0.02))
    tr = simulate(sc)
    err = position_error(tr, sc)
    assert err[0].max() > 2.0  # it really started away from the formation
    m = compute_metrics(tr, sc)
    assert m["collisions"] == 0
    assert m["settle_time_s"] < 100.0 and m["final_max_position_error"] < 0.01
    # headings converge to the leader's too
    dth = np.angle(np.exp(1j * (tr.pose[-1, :, 2] - tr.leader[-1, 2])))
    assert np.abs(dth).max() < 0.05


def test_seeded_runs_are_bit_for_bit_repeatable():
    sc = parse_scenario(small_raw(n=5, duration=20.0, obstacles=[[-2.0, 0.0]]))
    a, b = simulate(sc), simulate(sc)
    for f in Trajectory.FIELDS:
        assert np.array_equal(getattr(a, f), getattr(b, f)), f


def test_dense_and_verlet_pairs_agree():
    raw = small_raw(n=12, duration=30.0, obstacles=[[-2.0, 0.0], [-2.0, 2.5], [-2.0, -2.5]])
    raw["robots"]["ring"]["radius"] = 6.0
    sc = parse_scenario(raw)
    dense = simulate(sc, pair_finder="dense")
    verlet = simulate(sc, pair_finder="verlet")
    assert dense.frozen.any()  # the APF was really exercised
    for f in Trajectory.FIELDS:
        assert np.array_equal(getattr(dense, f), getattr(verlet, f)), f


def test_log_every_subsamples_the_same_run(tmp_path):
    sc = parse_scenario(small_raw(n=3, duration=5.0))
    full, sub = simulate(sc), simulate(sc, log_every=7)
    assert np.array_equal(full.pose[::7], sub.pose) and np.array_equal(full.t[::7], sub.t)
    sub.save(tmp_path / "t.npz")
    back = Trajectory.load(tmp_path / "t.npz")
    assert np.array_equal(back.v, sub.v) and back.frozen.dtype == bool


def test_paper_section_5_headline_results():
    """The paper: no collisions, freezing only early (≈25 s), convergence in ≈100 s."""
    sc = load_scenario(SCENARIOS / "paper.toml")
    tr = simulate(sc)
    m = compute_metrics(tr, sc)
    assert m["collisions"] == 0
    assert m["min_obstacle_distance"] > 0.3 and m["min_robot_distance"] > 0.3
    assert 0 < m["last_freeze_time_s"] < 30.0
    assert m["settle_time_s"] < 150.0  # well before the 250 s end
    assert m["final_max_position_error"] < 0.1
    # the velocity peaks happen near obstacles, inside an APF range
    assert m["max_abs_v"] > 1.0 and m["max_abs_v_obstacle_distance"] < 1.2


def test_paper_scenario_with_bases_limited_to_2_m_s_still_avoids_and_converges():
    """The limit the realtime runtime test uses (tests/test_runtime.py): it
    takes the 13 m/s peaks away, not the avoidance or the convergence."""
    sc = load_scenario(SCENARIOS / "paper.toml", ["control.v_max=2.0", "scenario.duration=90"])
    m = compute_metrics(simulate(sc), sc)
    assert m["max_abs_v"] == pytest.approx(2.0)
    assert m["collisions"] == 0 and m["min_robot_distance"] > 0.4
    assert m["settled"] and m["final_max_position_error"] < 0.05
