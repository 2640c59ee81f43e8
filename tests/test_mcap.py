"""run.mcap: `zenform run --mcap` records every message, one JSON Schema per kind."""

from __future__ import annotations

import json
from collections import Counter

import jsonschema
import msgpack
import pytest
import tomli_w
from mcap.reader import make_reader

from tests.conftest import finish_run, launch_run, small_raw
from zenform.outputs.mcap import McapRecorder, key_family, kind_schema
from zenform.transport.wire import KINDS, Command, Keys, Pose, encode


def _read(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(ch.topic, sc.name, json.loads(m.data)) for sc, ch, m in reader.iter_messages()]
    return summary, msgs


def test_key_family_hides_ids_and_cells():
    k = Keys("zenform/r1")
    assert key_family(k, "zenform/r1/robot/12/odom") == "robot/*/odom"
    assert key_family(k, "zenform/r1/cell/-3/4/robot/7/pose") == "cell/*/*/robot/*/pose"
    assert key_family(k, "zenform/r1/world/control") == "world/control"


def test_recorder_writes_valid_messages_and_counts_bad_ones(tmp_path):
    k = Keys("zenform/r1")
    rec = McapRecorder(tmp_path / "run.mcap", k)
    rec.on_sample(k.odom(1), encode(Pose(robot=1, step=3, t=0.3, x=1.0, y=2.0, theta=0.5)))
    cmd = Command(robot=1, step=3, t=0.3, v=0.2, w=-0.1, t_sense_wall=5.0, frozen=True)
    rec.on_sample(k.cmd(1), encode(cmd))
    rec.on_sample(k.cmd(2), encode(cmd))  # robot 1's command on robot 2's key
    rec.on_sample(k.cmd(1), b"\xc1 not msgpack")
    rec.on_sample(k.cmd(1), msgpack.packb([1, 99, 1, 0, 0.0, 0.0]))
    rec.close()
    assert rec.drops.snapshot() == {"id_mismatch": 1, "kind": 2}
    summary, msgs = _read(tmp_path / "run.mcap")
    assert [(t, s) for t, s, _ in msgs] == [
        ("robot/*/odom", "zenform.Pose"),
        ("robot/*/cmd", "zenform.Command"),
    ]
    assert msgs[1][2] == {
        "version": 1,
        "kind": 2,
        "robot": 1,
        "step": 3,
        "t": 0.3,
        "t_wall": msgs[1][2]["t_wall"],
        "v": 0.2,
        "w": -0.1,
        "t_sense_wall": 5.0,
        "ref_x": 0.0,
        "ref_y": 0.0,
        "ref_theta": 0.0,
        "frozen": True,
        "seq": -1,
    }
    for sid, schema in summary.schemas.items():
        assert schema.encoding == "jsonschema", sid
    for _, name, body in msgs:
        kind = body["kind"]
        assert name == f"zenform.{KINDS[kind].__name__}"
        jsonschema.validate(body, kind_schema(kind))


def test_kind_schemas_reject_a_wrong_field():
    bad = {"version": 1, "kind": 1, "robot": 0, "step": 0, "t": 0.0, "t_wall": 1.0, "x": "1"}
    bad |= {"y": 0.0, "theta": 0.0}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, kind_schema(1))
    for kind in KINDS:
        jsonschema.Draft202012Validator.check_schema(kind_schema(kind))


@pytest.mark.zenoh
def test_run_with_mcap_records_every_stream(tmp_path):
    n, dt, duration = 3, 0.05, 1.0
    scenario = tmp_path / "s.toml"
    scenario.write_text(tomli_w.dumps(small_raw(n=n, duration=duration, dt=dt)))
    out = tmp_path / "out"
    run = launch_run([str(scenario), "--out", str(out), "--mcap", "--no-rerun", "--no-report"])
    rc, text = finish_run(run, timeout=120)
    assert rc == 0, text[-3000:]
    summary, msgs = _read(out / "run.mcap")
    per_topic = Counter(t for t, _, _ in msgs)
    steps = round(duration / dt)
    # lockstep: worldsim sends each robot one odometry per step, each agent one command
    assert per_topic["robot/*/odom"] == n * steps
    assert n * steps <= per_topic["robot/*/cmd"] <= n * (steps + 1)
    assert per_topic["leader/state"] >= steps
    assert per_topic["world/clock"] >= steps
    poses = per_topic["robot/*/pose"] + per_topic["cell/*/*/robot/*/pose"]
    assert poses >= n * steps
    commands = Counter(b["command"] for t, _, b in msgs if t == "world/control")
    assert commands["start"] == 1 and commands["stop"] >= 1
    names = {s.name for s in summary.schemas.values()}
    assert {"zenform.Pose", "zenform.Command", "zenform.LeaderState", "zenform.Clock"} <= names
    assert {"zenform.Control", "zenform.Telemetry"} <= names
    assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
    assert all(c.message_encoding == "json" for c in summary.channels.values())
    odoms = [b for t, _, b in msgs if t == "robot/*/odom"]
    assert {b["robot"] for b in odoms} == set(range(n))
    assert sorted({b["step"] for b in odoms}) == list(range(steps))
