"""docs/scenario.schema.json: the scenario files validate; broken ones fail it and the parser."""

from __future__ import annotations

import copy
import json
import tomllib
from typing import Any

import jsonschema
import pytest

from tests.conftest import ROOT, SCENARIOS, small_raw
from zenform.config.errors import ScenarioError
from zenform.config.scenario import parse_scenario

SCHEMA = json.loads((ROOT / "docs" / "scenario.schema.json").read_text())
VALIDATOR = jsonschema.Draft202012Validator(SCHEMA)
FILES = sorted(SCENARIOS.glob("*.toml"))


def test_the_schema_is_a_valid_json_schema():
    jsonschema.Draft202012Validator.check_schema(SCHEMA)


def test_there_are_scenario_files():
    assert len(FILES) >= 2


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_every_scenario_file_validates(path):
    raw = tomllib.loads(path.read_text())
    errors = [e.message for e in VALIDATOR.iter_errors(raw)]
    assert errors == []
    parse_scenario(raw)  # and parses: the two agree on the files we ship


def _full() -> dict[str, Any]:
    """small_raw with every optional section and key the parsers accept."""
    raw = small_raw(n=4, obstacles=[[5.0, 5.0]], v_max=1.0, w_max=2.0)
    raw["control"]["excitation"] = {"amplitude": 0.5, "period": 4.0, "duty": 0.8}
    raw["leader"]["segments"].append({"duration": 2.0, "v": 0.1, "w": 0.05})
    raw["robots"]["ring"]["phase"] = 0.3
    raw["network"] = {
        "delay": 0.01,
        "jitter": 0.002,
        "jitter_dist": "pareto",
        "loss": 0.01,
        "duplicate": 0.0,
        "reorder": 0.1,
        "reorder_gap": 0.02,
        "burst": {"p_enter": 0.01, "p_exit": 0.5, "loss": 0.9},
        "kinds": {"leader": {"delay": 0.05}, "command": {"loss": 0.0}},
        "robots": {"2": {"loss": 0.1, "kinds": {"own_pose": {"delay": 0.02}}}},
        "links": [{"from": 0, "to": 1, "delay": 0.1}],
    }
    raw["faults"] = [
        {"at": 1.0, "kind": "kill_agent", "robot": 1},
        {"at": 1.0, "kind": "stop_agent", "robot": 2, "duration": 0.5},
        {"at": 2.0, "kind": "partition", "robots": [0, 1], "duration": 1.0},
        {"at": 3.0, "kind": "cut_pose_feed", "robot": 3, "duration": 1.0},
        {"at": 4.0, "kind": "restart_leader"},
    ]
    raw["runtime"] = {
        "control_rate": 50.0,
        "agents": {"1": {"clock_offset": 0.5, "clock_drift": 1e-3, "control_rate": 25.0}},
        "interest": True,
        "interest_margin": 2.0,
        "interest_cell": 1.5,
    }
    raw["agent"] = {"predict": "dead_reckoning", "publish_delta": 0.02, "heartbeat": 0.5}
    return raw


def test_a_scenario_with_every_section_and_key_validates():
    raw = _full()
    assert [e.message for e in VALIDATOR.iter_errors(raw)] == []
    parse_scenario(raw)
    explicit = copy.deepcopy(raw)
    del explicit["robots"]["ring"], explicit["robots"]["random_poses"]
    explicit["robots"]["displacements"] = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]
    explicit["robots"]["poses"] = [[-5.0, 0.0, 0.0], [-5.0, 3.0, 0.0], [-8, 0, 1], [-8, 3, 1]]
    explicit["robots"]["radius"] = [0.3, 0.3, 0.2, 0.2]
    assert [e.message for e in VALIDATOR.iter_errors(explicit)] == []
    parse_scenario(explicit)


def _set(raw: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(raw)
    *head, last = path.split(".")
    node: Any = out
    for p in head:
        node = node[int(p)] if isinstance(node, list) else node.setdefault(p, {})
    node[last] = value
    return out


def _drop(raw: dict[str, Any], path: str) -> dict[str, Any]:
    out = copy.deepcopy(raw)
    *head, last = path.split(".")
    node: Any = out
    for p in head:
        node = node[p]
    del node[last]
    return out


BROKEN = {
    "unknown section": lambda r: _set(r, "robot.radius", 0.3),
    "unknown control key": lambda r: _set(r, "control.gain", 1.0),
    "negative dt": lambda r: _set(r, "scenario.dt", -0.01),
    "no duration": lambda r: _drop(r, "scenario.duration"),
    "seed as text": lambda r: _set(r, "scenario.seed", "3"),
    "empty leader segments": lambda r: _set(r, "leader.segments", []),
    "ring of zero": lambda r: _set(r, "robots.ring.count", 0),
    "ring and displacements": lambda r: _set(r, "robots.displacements", [[1.0, 0.0]] * 4),
    "neither poses nor random_poses": lambda r: _drop(r, "robots.random_poses"),
    "obstacle without position": lambda r: _set(r, "obstacles", [{"radius": 0.3}]),
    "loss above 1": lambda r: _set(r, "network.loss", 1.5),
    "unknown stream kind": lambda r: _set(r, "network.kinds", {"odometry": {"delay": 0.1}}),
    "unknown jitter distribution": lambda r: _set(r, "network.jitter_dist", "cauchy"),
    "link without to": lambda r: _set(r, "network.links", [{"from": 0, "delay": 0.1}]),
    "unknown fault": lambda r: _set(r, "faults", [{"at": 1.0, "kind": "explode"}]),
    "kill_agent without robot": lambda r: _set(r, "faults", [{"at": 1.0, "kind": "kill_agent"}]),
    "kill_leader with a robot": lambda r: _set(
        r, "faults", [{"at": 1.0, "kind": "kill_leader", "robot": 1}]
    ),
    "partition without robots": lambda r: _set(
        r, "faults", [{"at": 1.0, "kind": "partition", "duration": 1.0}]
    ),
    "interest as text": lambda r: _set(r, "runtime.interest", "yes"),
    "zero interest margin": lambda r: _set(r, "runtime.interest_margin", 0.0),
    "clock drift of one": lambda r: _set(r, "runtime.agents", {"1": {"clock_drift": 1.0}}),
    "unknown runtime key": lambda r: _set(r, "runtime.threads", 4),
    "unknown predictor": lambda r: _set(r, "agent.predict", "kalman"),
    "negative publish_delta": lambda r: _set(r, "agent.publish_delta", -0.01),
    "zero heartbeat": lambda r: _set(r, "agent.heartbeat", 0.0),
    "unknown agent key": lambda r: _set(r, "agent.horizon", 1.0),
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_a_broken_scenario_fails_the_schema_and_the_parser(name):
    raw = BROKEN[name](_full())
    assert list(VALIDATOR.iter_errors(raw)), f"the schema accepts {name}"
    with pytest.raises(ScenarioError):
        parse_scenario(raw)


def test_every_predict_the_parser_takes_the_schema_takes():
    from zenform.config.sensing import PREDICTS

    assert SCHEMA["properties"]["agent"]["properties"]["predict"]["enum"] == list(PREDICTS)
    for predict in PREDICTS:
        raw = _set(_full(), "agent.predict", predict)
        raw["agent"]["publish_delta"] = 0.0  # predict = "law" needs every pose
        assert [e.message for e in VALIDATOR.iter_errors(raw)] == []
        assert parse_scenario(raw).agent.predict == predict


@pytest.mark.parametrize(
    ("name", "change", "said"),
    [
        ("seed 7.0", lambda r: _set(r, "scenario.seed", 7.0), "integers written as integers"),
        (
            "a radius per robot, one short",
            lambda r: _set(r, "robots.radius", [0.3] * 3),  # _full has 4 robots
            "radius and range lists as long as the robot count",
        ),
    ],
)
def test_what_only_the_parser_refuses_the_schema_s_description_names(name, change, said):
    """JSON Schema cannot hold these (7.0 is an integer to it; a list's length
    cannot follow another list's): the schema passes them, so it must say so."""
    raw = change(_full())
    assert not list(VALIDATOR.iter_errors(raw)), f"the schema now refuses {name}: drop it here"
    with pytest.raises(ScenarioError):
        parse_scenario(raw)
    assert said in SCHEMA["description"]
