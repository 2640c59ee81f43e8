import json
import tomllib

import numpy as np
import tomli_w

from launch.cli import build_parser, main
from tests.conftest import small_raw
from zenform.law.simulate import Trajectory


def _write(tmp_path, raw):
    f = tmp_path / "s.toml"
    f.write_text(tomli_w.dumps(raw))
    return f


def test_simulate_writes_the_result_folder(tmp_path):
    f = _write(tmp_path, small_raw(n=3, duration=4.0, obstacles=[[-2.0, 0.0]]))
    out = tmp_path / "out"
    assert main(["simulate", str(f), "--out", str(out), "--set", "control.c2=0.6"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"trajectory.npz", "metrics.json", "scenario.toml", "report.png"} <= names
    m = json.loads((out / "metrics.json").read_text())
    for key in (
        "collisions",
        "min_robot_distance",
        "min_obstacle_distance",
        "settle_time_s",
        "final_max_position_error",
        "last_freeze_time_s",
        "max_abs_v",
        "max_abs_w",
    ):
        assert key in m
    resolved = tomllib.loads((out / "scenario.toml").read_text())
    assert resolved["control"]["c2"] == 0.6 and len(resolved["robots"]["poses"]) == 3
    tr = Trajectory.load(out / "trajectory.npz")
    assert tr.pose.shape == (400, 3, 3)


def test_report_rebuilds_metrics_from_recorded_data(tmp_path):
    f = _write(tmp_path, small_raw(n=3, duration=3.0))
    out = tmp_path / "out"
    main(["simulate", str(f), "--out", str(out), "--no-report"])
    before = json.loads((out / "metrics.json").read_text())
    (out / "metrics.json").unlink()
    assert main(["report", str(out)]) == 0
    after = json.loads((out / "metrics.json").read_text())
    assert after == before and (out / "report.png").exists()


def test_bad_scenario_is_a_clear_error_not_a_traceback(tmp_path, capsys):
    raw = small_raw()
    raw["scenario"]["dt"] = -1
    f = _write(tmp_path, raw)
    assert main(["simulate", str(f), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "scenario.dt = -1" in err and "Traceback" not in err


def test_parser_knows_the_subcommands():
    p = build_parser()
    ns = p.parse_args(["simulate", "x.toml", "--log-every", "5"])
    assert ns.command == "simulate" and ns.log_every == 5
    assert np.isscalar(ns.log_every)
