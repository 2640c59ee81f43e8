"""The metrics computed a block of samples at a time are those of the whole run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.conftest import small_raw
from zenform.config.scenario import load_scenario, parse_scenario
from zenform.law.simulate import Trajectory, simulate
from zenform.outputs import metrics
from zenform.outputs.metrics import BLOCK, compute_metrics, position_error


def whole_run(tr: Trajectory, sc) -> dict[str, float | None]:
    """Collisions, contacts and least distances over the whole (K, ...) arrays at once
    (None where there is no such pair, as compute_metrics says)."""
    pose = tr.pose

    def entries(inside: np.ndarray) -> int:
        prev = np.vstack([np.zeros((1, inside.shape[1]), dtype=bool), inside[:-1]])
        return int(np.count_nonzero(inside & ~prev))

    def norm(d: np.ndarray) -> np.ndarray:  # sqrt(dx² + dy²), as the metrics take it
        return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])

    def least(d: np.ndarray) -> float | None:
        return float(d.min()) if d.size and np.isfinite(d.min()) else None

    iu, ju = np.triu_indices(sc.n_robots, 1)
    rr = norm(pose[:, iu, :2] - pose[:, ju, :2])
    ro = norm(pose[:, :, None, :2] - sc.obstacles[None, None]).reshape(pose.shape[0], -1)
    collide_ro = np.broadcast_to(sc.obstacle_radius[None], (sc.n_robots, sc.n_obstacles))
    touch_ro = sc.obstacle_radius[None] + sc.radius[:, None]
    return {
        "collisions": entries(rr < np.maximum(sc.radius[iu], sc.radius[ju]))
        + entries(ro < collide_ro.reshape(-1)),
        "body_contacts": entries(rr < sc.radius[iu] + sc.radius[ju])
        + entries(ro < touch_ro.reshape(-1)),
        "min_robot_distance": least(rr),
        "min_obstacle_distance": least(ro),
    }


def walk(sc, k: int, seed: int) -> Trajectory:
    """Robots wandering in a 3 m box: pairs come within range and leave again,
    across the blocks' borders."""
    rng = np.random.default_rng(seed)
    tr = Trajectory.empty(k, sc.n_robots)
    tr.t[:] = np.arange(k) * sc.dt
    tr.pose[:] = np.cumsum(rng.normal(0.0, 0.05, (k, sc.n_robots, 3)), axis=0) % 3.0
    tr.desired[:] = tr.pose
    tr.v[:], tr.w[:], tr.frozen[:] = 0.0, 0.0, False
    tr.leader[:] = rng.normal(0.0, 1.0, (k, 3))
    return tr


@pytest.mark.parametrize("k", [1, 2, BLOCK - 1, BLOCK, BLOCK + 1, 2 * BLOCK + 1, 5000])
def test_the_blocks_count_what_the_whole_run_counts(k: int) -> None:
    sc = load_scenario("scenarios/paper.toml")
    tr = walk(sc, k, seed=k)
    m = compute_metrics(tr, sc)
    want = whole_run(tr, sc)
    assert {key: m[key] for key in want} == want
    assert k < 3 or m["collisions"] > 0  # the walk does what it is for
    live = tr.leader[:, None, :2] + sc.displacements[None]
    np.testing.assert_array_equal(
        position_error(tr, sc), np.hypot(*(live - tr.pose[..., :2]).transpose(2, 0, 1))
    )


def test_a_contact_held_across_a_block_border_is_one_entry() -> None:
    """Robots 0 and 1 touching from sample BLOCK − 5 to BLOCK + 5, the rest far apart."""
    sc = load_scenario("scenarios/paper.toml")
    k = 2 * BLOCK
    tr = walk(sc, k, seed=1)
    tr.pose[:, :, :2] = 100.0 + 10.0 * np.arange(sc.n_robots)[None, :, None]
    tr.pose[BLOCK - 5 : BLOCK + 5, 1, :2] = tr.pose[BLOCK - 5 : BLOCK + 5, 0, :2] + [0.5, 0.0]
    m = compute_metrics(tr, sc)
    assert (m["collisions"], m["body_contacts"]) == (0, 1)
    assert m["min_robot_distance"] == 0.5


def test_a_nan_pose_in_a_later_block_is_no_least_distance() -> None:
    sc = load_scenario("scenarios/paper.toml")
    tr = walk(sc, 3 * BLOCK, seed=2)
    tr.pose[2 * BLOCK + 7, 3, 0] = math.nan
    m = compute_metrics(tr, sc)
    assert m["min_robot_distance"] is None and m["min_obstacle_distance"] is None
    assert m["diverged"] is True


def test_the_scan_holds_one_block_at_a_time(monkeypatch: pytest.MonkeyPatch) -> None:
    """What it is for: no temporary of the whole run's size (see metrics.BLOCK)."""
    sc = load_scenario("scenarios/paper.toml")
    tr = walk(sc, 4 * BLOCK, seed=3)
    seen: list[int] = []
    real = metrics.robot_distances

    def spy(pose: np.ndarray) -> np.ndarray:
        seen.append(pose.shape[0])
        return real(pose)

    monkeypatch.setattr(metrics, "robot_distances", spy)
    compute_metrics(tr, sc)
    assert seen == [BLOCK] * 4


@pytest.mark.parametrize(
    ("n", "obstacles", "log_every"),
    [(1, [], 1), (1, [[-4.0, 0.5]], 1), (4, [], 3), (4, [[-4.0, 0.5], [-6.0, -1.0]], 7)],
)
def test_the_blocks_count_as_the_whole_run_with_few_robots_or_none_of_the_obstacles(
    n: int, obstacles: list[list[float]], log_every: int
) -> None:
    """One robot (no pair), no obstacle, samples of every k-th step: a real run
    of 60 s whose samples span blocks, against the whole-run arrays."""
    sc = parse_scenario(small_raw(n=n, duration=60.0, obstacles=obstacles))
    tr = simulate(sc, log_every=log_every)
    assert tr.t.size > BLOCK or log_every > 1
    m = compute_metrics(tr, sc, log_every)
    want = whole_run(tr, sc)
    assert {key: m[key] for key in want} == want
    assert (m["min_robot_distance"] is None) == (n == 1)
    assert (m["min_obstacle_distance"] is None) == (not obstacles)
