"""The Fig. 9 report: panels, image size, edge cases, decimation."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from zenform.config.scenario import Scenario, parse_scenario
from zenform.law.simulate import Trajectory, simulate
from zenform.outputs.metrics import BLOCK, compute_metrics, robot_distances
from zenform.outputs.report import (
    DPI,
    FIGSIZE,
    INFO_LABEL,
    MAX_POINTS,
    PANEL_TITLES,
    build_figure,
    distance_envelope,
    envelope,
    unwrapped_headings,
    write_report,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
WIDTH, HEIGHT = 1620, 1800  # 18 × 20 in at 90 dpi

EXPECTED_TITLES = [
    "a) Locations of robots in XY-plane",
    "b) x coordinates as a function of time",
    "c) y coordinates as a function of time",
    "d) Robot orientation as a function of time",
    "e) Error in x coordinates as a function of time",
    "f) Error in y coordinates as a function of time",
    "g) Orientation error as a function of time",
    "h) Linear velocity control",
    "i) Angular velocity control",
    "j) 'Freeze' signal",
    "k) Distances between robots",
]


def tiny_raw(**robots: object) -> dict:
    raw = {
        "scenario": {"name": "tiny", "duration": 5.0, "dt": 0.05, "seed": 1},
        "control": {"c1": 0.1, "c2": 0.5, "t_u": 1.0},
        "leader": {"pose": [0.0, 0.0, 0.0], "segments": [{"duration": 5.0, "v": 0.2, "w": 0.0}]},
        "robots": {
            "radius": 0.3,
            "range": 1.2,
            "displacements": [[0.0, 1.5], [0.0, -1.5], [-1.5, 0.0]],
            "poses": [[-3.0, 1.0, 0.0], [-3.0, -1.0, 0.5], [-4.0, 0.0, -1.0]],
        },
        "obstacles": [{"position": [-1.5, 0.0], "radius": 0.3, "range": 1.2}],
    }
    raw["robots"].update(robots)
    return raw


@pytest.fixture(scope="module")
def tiny() -> tuple[Trajectory, Scenario]:
    sc = parse_scenario(tiny_raw())
    return simulate(sc), sc


def data_axes(fig):
    return [ax for ax in fig.axes if ax.get_label() != INFO_LABEL]


def read_png(path: Path) -> np.ndarray:
    assert path.read_bytes()[:8] == PNG_MAGIC
    return imread(path)


def test_panel_titles_match_the_paper():
    assert list(PANEL_TITLES) == EXPECTED_TITLES
    assert (round(FIGSIZE[0] * DPI), round(FIGSIZE[1] * DPI)) == (WIDTH, HEIGHT)


def test_write_report_png(tiny, tmp_path):
    tr, sc = tiny
    assert tr.frozen.any(), "the tiny scenario should exercise the freeze panel"
    out = write_report(tr, sc, tmp_path / "sub" / "report.png", compute_metrics(tr, sc))
    assert out == tmp_path / "sub" / "report.png"
    img = read_png(out)
    assert img.shape[:2] == (HEIGHT, WIDTH)
    # not a blank canvas: many distinct colours were drawn
    rgb = (img[..., :3] * 255).astype(np.uint32)
    assert len(np.unique(rgb[..., 0] << 16 | rgb[..., 1] << 8 | rgb[..., 2])) > 50


def test_info_panel_names_speed_limits_only_when_set(tiny):
    tr, sc = tiny

    def text(s: Scenario) -> str:
        info = next(ax for ax in build_figure(tr, s).axes if ax.get_label() == INFO_LABEL)
        return str(info.texts[0].get_text())

    assert "limited" not in text(sc)  # the paper's law: no limit to mention
    raw = tiny_raw()
    raw["control"]["v_max"] = 2.0
    assert "limited: v_max = 2 m/s" in text(parse_scenario(raw))


def test_figure_axes_and_titles(tiny):
    tr, sc = tiny
    m = compute_metrics(tr, sc)
    fig = build_figure(tr, sc, m)
    axes = data_axes(fig)
    assert len(axes) == 11
    assert [ax.get_title(loc="left") for ax in axes] == list(PANEL_TITLES)
    info = [ax for ax in fig.axes if ax.get_label() == INFO_LABEL]
    assert len(info) == 1 and not info[0].axison
    assert "collisions" in info[0].texts[0].get_text()

    title = fig.get_suptitle()
    assert "tiny" in title and "3 robots, 1 obstacle\n" in title
    assert f"collisions: {m['collisions']}" in title
    assert "min robot distance" in title and "settle time" in title

    a = axes[0]
    labels = [ln.get_label() for ln in a.lines]
    assert labels == ["robot 0", "robot 1", "robot 2", "leader"]
    assert a.lines[-1].get_linestyle() == "--"
    # the obstacle: filled disc of radius r and dashed circle of range R
    circles = sorted(a.patches, key=lambda p: p.get_radius())
    assert [c.get_radius() for c in circles] == [0.3, 1.2]
    assert circles[0].get_fill() and not circles[1].get_fill()
    assert a.get_aspect() == 1.0
    # robot paths end where the robots end
    for i, ln in enumerate(a.lines[:3]):
        np.testing.assert_allclose(ln.get_xydata()[-1], tr.pose[-1, i, :2])


def test_time_series_panels(tiny):
    tr, sc = tiny
    n = sc.n_robots
    axes = data_axes(build_figure(tr, sc))
    b, c, d, e, f, g, h, i, j, k = axes[1:]
    for ax in (b, c, d):
        assert len(ax.lines) == 2 * n  # robot + desired (dashed)
        assert all(ln.get_linestyle() == "--" for ln in ax.lines[n:])
    np.testing.assert_allclose(b.lines[0].get_ydata(), tr.pose[:, 0, 0])
    np.testing.assert_allclose(c.lines[n + 1].get_ydata(), tr.desired[:, 1, 1])
    # errors are desired − actual w.r.t. the recorded desired; (g) wrapped
    np.testing.assert_allclose(e.lines[-1].get_ydata(), tr.desired[:, 2, 0] - tr.pose[:, 2, 0])
    np.testing.assert_allclose(f.lines[-1].get_ydata(), tr.desired[:, 2, 1] - tr.pose[:, 2, 1])
    gy = np.concatenate([ln.get_ydata() for ln in g.lines[1:]])  # [0] is the zero line
    assert np.all(gy > -np.pi) and np.all(gy <= np.pi)
    np.testing.assert_allclose(h.lines[1].get_ydata(), tr.v[:, 1])
    np.testing.assert_allclose(i.lines[2].get_ydata(), tr.w[:, 2])
    # freeze lanes: robot i's lane sits at i, raised while frozen
    for r in range(n):
        np.testing.assert_allclose(j.lines[r].get_ydata(), r + 0.7 * tr.frozen[:, r])
    # distances: 3 pairs, lines at 2r and r
    hlines = [ln.get_ydata()[0] for ln in k.lines if ln.get_linestyle() in ("--", ":")]
    assert sorted(hlines) == [0.3, 0.6]
    pairs = [ln for ln in k.lines if ln.get_linestyle() == "-" and len(ln.get_xdata()) > 1]
    assert len(pairs) == 3
    assert k.get_ylim()[0] == 0.0


def test_single_robot_no_obstacles_renders(tmp_path):
    raw = tiny_raw(displacements=[[0.0, 1.0]], poses=[[-2.0, 0.0, 0.0]])
    del raw["obstacles"]
    sc = parse_scenario(raw)
    tr = simulate(sc)
    fig = build_figure(tr, sc, compute_metrics(tr, sc))
    axes = data_axes(fig)
    assert len(axes) == 11
    assert [ln.get_label() for ln in axes[0].lines] == ["robot 0", "leader"]
    assert not axes[0].patches
    assert any("no robot pairs" in t.get_text() for t in axes[10].texts)
    assert "1 robot, 0 obstacles" in fig.get_suptitle()
    assert "min robot distance: —" in fig.get_suptitle()
    img = read_png(write_report(tr, sc, tmp_path / "one.png"))
    assert img.shape[:2] == (HEIGHT, WIDTH)


def test_zero_samples(tiny, tmp_path):
    _, sc = tiny
    tr = simulate(sc, steps=0)
    assert tr.t.shape == (0,)
    fig = build_figure(tr, sc)
    assert len(fig.axes) == 1 and not fig.axes[0].axison
    assert [t.get_text() for t in fig.axes[0].texts] == ["no samples"]
    assert "tiny" in fig.get_suptitle()
    img = read_png(write_report(tr, sc, tmp_path / "empty.png", compute_metrics(tr, sc)))
    assert img.shape[:2] == (HEIGHT, WIDTH)


def test_one_sample_and_nan(tiny, tmp_path):
    tr, sc = tiny
    one = simulate(sc, steps=1)
    fig = build_figure(one, sc)
    assert len(data_axes(fig)) == 11
    assert data_axes(fig)[7].lines[0].get_marker() == "o"  # a lone sample is visible
    write_report(one, sc, tmp_path / "one.png")

    holed = dataclasses.replace(tr, pose=tr.pose.copy(), v=tr.v.copy())
    holed.pose[10:20, 1] = np.nan
    holed.v[30:, 0] = np.nan
    img = read_png(write_report(holed, sc, tmp_path / "nan.png", compute_metrics(holed, sc)))
    assert img.shape[:2] == (HEIGHT, WIDTH)


def test_envelope_keeps_spikes_and_bounds_points():
    k = 25000
    t = np.arange(k) * 0.01
    y = np.zeros((k, 2))
    y[12345, 0] = 12.9  # a one-sample velocity peak
    y[777, 1] = -3.0
    y[20000:20100, 1] = np.nan
    tt, yy = envelope(t, y)
    assert tt.shape == yy.shape and tt.shape[0] <= MAX_POINTS
    assert np.nanmax(yy[:, 0]) == 12.9
    assert t[12345] in tt[:, 0]
    assert np.nanmin(yy[:, 1]) == -3.0
    assert np.all(np.diff(tt, axis=0) >= 0)  # time order kept
    assert np.isnan(yy[:, 1]).any()  # the all-NaN stretch stays a gap
    # short series pass through untouched
    ts, ys = envelope(t[:100], y[:100])
    np.testing.assert_array_equal(ys, y[:100])
    np.testing.assert_array_equal(ts[:, 1], t[:100])


@pytest.mark.parametrize("k", [3, MAX_POINTS, MAX_POINTS + 1, BLOCK + 7, 3 * BLOCK, 25000])
def test_the_pair_distances_in_blocks_are_those_of_the_whole_run(k: int) -> None:
    """Panel k's envelope and closest approach, a block of buckets at a time:
    the whole run's, NaN poses, a tie across blocks and an all-NaN block included."""
    rng = np.random.default_rng(k)
    pose = np.cumsum(rng.normal(0.0, 0.05, (k, 6, 3)), axis=0) % 3.0
    pose[k // 3, 2, 0] = np.nan
    if k > 2 * BLOCK:  # the second block all NaN (blocks of whole buckets: report.py)
        b = math.ceil(k / (MAX_POINTS // 2))
        step = max(1, BLOCK // b) * b
        pose[step : 2 * step] = np.nan
        pose[k - 2, :2, :2] = pose[5, :2, :2]  # the first closest pair again, later
        pose[5, 1, :2] = pose[5, 0, :2] + [1e-6, 0.0]
        pose[k - 2, 1, :2] = pose[k - 2, 0, :2] + [1e-6, 0.0]
    t = np.arange(k) * 0.01
    d = robot_distances(pose)
    tt, dd = envelope(t, d)
    got = distance_envelope(t, pose)
    np.testing.assert_array_equal(got.t, tt)
    np.testing.assert_array_equal(got.d, dd)
    assert got.pairs == d.shape[1] == 15
    cols = d.T  # the first smallest in row-major order, as np.nanargmin gives it
    kk, p = np.unravel_index(int(np.nanargmin(d)), d.shape)
    assert got.closest == (kk, p, float(d[kk, p]))
    assert k <= 2 * BLOCK or (kk, p) == (5, 0)
    assert np.nanmin(cols) == got.closest[2]


def test_unwrapped_headings_follow_the_reference():
    t = np.linspace(0.0, 20.0, 2001)
    ref = np.mod(0.5 * t + np.pi, 2 * np.pi) - np.pi  # wraps several times
    theta = ref - 0.3 + 2 * np.pi  # same angle seen one turn away
    th, rf = unwrapped_headings(theta[:, None], ref[:, None])
    assert np.all(np.abs(np.diff(rf[:, 0])) < 0.1)  # continuous
    np.testing.assert_allclose(rf[:, 0] - th[:, 0], 0.3, atol=1e-9)
