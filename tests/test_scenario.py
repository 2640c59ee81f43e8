import copy
import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.conftest import SCENARIOS, small_raw
from zenform.config.scenario import (
    ScenarioError,
    apply_overrides,
    dump_scenario,
    load_scenario,
    parse_scenario,
    random_poses,
    write_scenario,
)


def test_paper_scenario_is_section_5():
    sc = load_scenario(SCENARIOS / "paper.toml")
    assert sc.n_robots == 15 and sc.n_obstacles == 7
    assert np.allclose(np.hypot(*sc.displacements.T), 5.0)
    assert np.all(sc.radius == 0.3) and np.all(sc.range == 1.2)
    gaps = np.diff(sc.obstacles[:, 1])
    assert np.allclose(gaps, 2.5) and np.allclose(gaps - 2 * 1.2, 0.1)  # 0.1 m slots
    c = sc.control
    assert (c.c1, c.c2, c.t_u, c.amplitude, c.period, c.duty) == (0.1, 0.5, 1.0, 0.5, 4.0, 0.8)
    assert [s.v for s in sc.leader.segments] == [0.2] * 5
    assert [s.w for s in sc.leader.segments] == [0.0, 0.05, 0.0, 0.05, 0.0]
    assert sc.duration == 250.0 and sc.dt == 0.01 and sc.n_steps == 25000
    # start poses at least R apart and behind the barrier
    d = np.hypot(*(sc.poses[:, None, :2] - sc.poses[None, :, :2]).transpose(2, 0, 1))
    assert d[np.triu_indices(15, 1)].min() >= 1.2
    assert np.all(sc.poses[:, 0] < sc.obstacles[:, 0].min() - 1.2)


# A run of every node in one process (the in-memory transport, lockstep) of the
# scenario argv[1] (with the --set flags after argv[2]), then whether numpy.random
# was ever imported.
_RUN_AND_SAY = """
import sys
from launch.cli import main
main(["run", sys.argv[1], *sys.argv[3:], "--transport", "memory", "--run-mode", "lockstep",
      "--out", sys.argv[2], "--no-report", "--no-rerun", "--quiet"])
print("numpy.random" in sys.modules)
"""


def test_nodes_of_a_resolved_scenario_draw_nothing(tmp_path):
    """The launcher hands its children the resolved scenario (launch/main.py, "One
    scenario file"): with it no node imports numpy.random (and the OpenSSL that
    comes with it, 5.8 MB of an agent's RSS); with the source, whose start poses
    are drawn, every one would."""
    sets = ["scenario.duration=0.3", "scenario.dt=0.05"]
    resolved = write_scenario(load_scenario(SCENARIOS / "paper.toml", sets), tmp_path / "s.toml")
    assert resolved.read_text() == dump_scenario(load_scenario(SCENARIOS / "paper.toml", sets))
    said = {}
    for name, path, flags in (
        ("resolved", resolved, []),
        ("source", SCENARIOS / "paper.toml", [a for o in sets for a in ("--set", o)]),
    ):
        argv = [sys.executable, "-c", _RUN_AND_SAY, str(path), str(tmp_path / name), *flags]
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        said[name] = proc.stdout.strip().splitlines()[-1]
    assert said == {"resolved": "False", "source": "True"}


def test_resolved_scenario_round_trips():
    sc = load_scenario(SCENARIOS / "paper.toml")
    again = parse_scenario(tomllib.loads(dump_scenario(sc)))
    for f in ("poses", "displacements", "obstacles", "radius", "range"):
        assert np.array_equal(getattr(sc, f), getattr(again, f))
    assert again.control == sc.control and again.leader == sc.leader


def test_seeded_generators_are_repeatable_and_seed_dependent():
    a = random_poses(10, (0, 10), (0, 10), 1.0, seed=5)
    b = random_poses(10, (0, 10), (0, 10), 1.0, seed=5)
    c = random_poses(10, (0, 10), (0, 10), 1.0, seed=6)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_overrides():
    raw = apply_overrides(
        small_raw(), ["control.c2=0.4", "scenario.name=other", "leader.pose=[1, 2, 0]"]
    )
    sc = parse_scenario(raw)
    assert sc.control.c2 == 0.4 and sc.name == "other" and sc.leader.pose == (1.0, 2.0, 0.0)
    with pytest.raises(ScenarioError, match="expected key=value"):
        apply_overrides(small_raw(), ["control.c2"])


def test_an_override_reaches_into_arrays_by_index():
    """obstacles.1.radius failed with "obstacles is not a table": no sweep could
    vary one obstacle, a leader segment or a start pose."""
    raw = small_raw(n=2, obstacles=[[5.0, 5.0], [9.0, 9.0]])
    raw["leader"]["segments"].append({"duration": 2.0, "v": 0.1, "w": 0.05})
    del raw["robots"]["random_poses"]
    raw["robots"]["poses"] = [[-6.0, 0.0, 0.0], [-8.0, 0.0, 0.0]]
    sets = ["obstacles.1.radius=0.45", "leader.segments.1.v=0.2", "robots.poses.0=[-7, 1, 0]"]
    sc = parse_scenario(apply_overrides(raw, sets))
    assert sc.obstacle_radius.tolist() == [0.3, 0.45]
    assert sc.poses[0].tolist() == [-7.0, 1.0, 0.0] and sc.poses[1].tolist() == [-8.0, 0.0, 0.0]
    assert sc.leader.segments[1].v == 0.2
    assert raw["obstacles"][1]["radius"] == 0.3  # a copy: the raw mapping is as it was
    with pytest.raises(ScenarioError, match=r"obstacles is an array of 2; \"2\" is not an index"):
        apply_overrides(raw, ["obstacles.2.radius=0.4"])
    with pytest.raises(ScenarioError, match=r"expected an index 0\.\.1, e\.g\. obstacles\.0"):
        apply_overrides(raw, ["obstacles.radius=0.4"])
    for bad in ("obstacles.-1.radius=0.4", "obstacles.\u00b2.radius=0.4"):  # "²" is a digit
        with pytest.raises(ScenarioError, match="is not an index of it"):
            apply_overrides(raw, [bad])
    with pytest.raises(ScenarioError, match=r"expected none: the array is empty\)"):
        apply_overrides({**raw, "obstacles": []}, ["obstacles.0.radius=0.4"])


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (("scenario", "dt"), -0.01, r"scenario\.dt = -0\.01: expected a number > 0"),
        (("scenario", "dt"), "fast", r"scenario\.dt = \"fast\": expected a number"),
        (("scenario", "duration"), math.nan, r"scenario\.duration = nan: expected a finite number"),
        (("scenario", "seed"), -1, r"scenario\.seed = -1: expected an integer >= 0"),
        (("control", "c2"), 0, r"control\.c2 = 0: expected a number > 0"),
        (("control", "c2"), True, r"control\.c2 = True: expected a number"),
        (("control", "gain"), 1.0, r"control\.gain: unknown key"),
        (("robots", "range"), 0.2, r"robots\.range = 0\.2: expected ranges R greater than radii r"),
        (
            ("robots", "radius"),
            [0.3, 0.3],
            r"robots\.radius = \[0\.3, 0\.3\]: expected a list of 4",
        ),
        (("leader", "segments"), [], r"leader\.segments = \[\]: expected a non-empty list"),
        (("leader", "pose"), [0, 0], r"leader\.pose = \[0, 0\]: expected a list of 3 numbers"),
        (("bogus",), {}, r"\[bogus\]: unknown section"),
    ],
)
def test_bad_values_are_named(path, value, message):
    raw = small_raw()
    node = raw
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(raw)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda r: r["control"].update(excitation={"amp": 1.0}), r"control\.excitation\.amp"),
        (lambda r: r["leader"]["segments"][0].update(speed=1.0), r"leader\.segments\[0\]\.speed"),
        (lambda r: r.update(obstacles=[{"position": [0, 0], "size": 1}]), r"obstacles\[0\]\.size"),
        (lambda r: r.update(runtime={"rate": 50}), r"runtime\.rate"),
        (lambda r: r.update(runtime={"agents": {"1": {"dt": 1}}}), r"runtime\.agents\.1\.dt"),
    ],
)
def test_unknown_keys_are_named_with_the_expected_ones(edit, message):
    raw = small_raw()
    edit(raw)
    with pytest.raises(ScenarioError, match=message + r": unknown key; expected \w"):
        parse_scenario(raw)


def test_bad_file_names_the_file(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[scenario\nname = 1")
    with pytest.raises(ScenarioError, match=r"broken\.toml: not valid TOML"):
        load_scenario(f)
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "missing.toml")
    f.write_text(
        '[scenario]\nduration = 10\ndt = 0.5\n[leader]\nsegments = [{duration = 1, v = "x"}]\n'
    )
    with pytest.raises(ScenarioError, match=r"broken\.toml: leader\.segments\[0\]\.v = \"x\""):
        load_scenario(f)


def test_impossible_random_box_is_an_error_not_a_hang():
    raw = small_raw(n=30)
    raw["robots"]["random_poses"] = {"x": [0, 1], "y": [0, 1], "min_spacing": 1.0}
    with pytest.raises(ScenarioError, match="could place only"):
        parse_scenario(raw)


NUMERIC_KEYS = [
    ("scenario", "duration"),
    ("scenario", "dt"),
    ("control", "c1"),
    ("control", "c2"),
    ("control", "t_u"),
    ("control", "v_t"),
]
bad_numbers = st.one_of(
    st.floats(max_value=0.0, allow_nan=False)
    | st.just(math.nan)
    | st.just(math.inf)
    | st.just(-math.inf),
    st.text(max_size=5),
    st.booleans(),
    st.lists(st.integers(), max_size=2),
    st.none(),
)


@settings(max_examples=300, deadline=None)
@given(key=st.sampled_from(NUMERIC_KEYS), value=bad_numbers)
def test_rejected_values_property(key, value):
    raw = copy.deepcopy(small_raw())
    if value is None:
        raw[key[0]][key[1]] = {}
    else:
        raw[key[0]][key[1]] = value
    if key == ("control", "v_t") and isinstance(value, float) and value == 0.0:
        return  # v_t = 0 is allowed: it switches Assumption 3 off
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(raw)
    assert f"{key[0]}.{key[1]}" in str(exc.value)
