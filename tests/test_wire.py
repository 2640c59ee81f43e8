"""zenform.transport.wire: keys, round trips, every validation branch, and fuzzing."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from zenform.transport import wire
from zenform.transport.wire import (
    MAX_OBSTACLES,
    MAX_PAYLOAD,
    MAX_TELEMETRY_ITEMS,
    WIRE_VERSION,
    Clock,
    Command,
    Control,
    DropCounter,
    Keys,
    LeaderState,
    Obstacles,
    Pose,
    Telemetry,
    WireError,
    decode,
    encode,
    robot_id_in_key,
    safe_decode,
)

K = Keys("zenform/run42")

SAMPLES = [
    Pose(robot=3, step=7, t=0.07, t_wall=1.7e9, x=1.0, y=-2.0, theta=0.5),
    Command(
        robot=3,
        step=7,
        t=0.07,
        t_wall=1.7e9,
        v=0.2,
        w=-0.1,
        t_sense_wall=1.7e9 - 0.01,
        ref_x=1.0,
        ref_y=-2.0,
        ref_theta=0.5,
        frozen=True,
    ),
    LeaderState(step=1, t=0.01, t_wall=1.7e9, x=0.0, y=0.0, theta=0.0, v=0.2, w=0.0),
    Clock(step=100, t=1.0, t_wall=1.7e9, running=True),
    Telemetry(
        robot=9999,
        step=0,
        t=0.0,
        t_wall=1.7e9,
        values={"frozen": True, "E_x": 0.1, "E_y": -0.2, "e_theta": 0.0, "age/2": 3, "n": -4},
    ),
    Obstacles(step=0, t=0.0, t_wall=1.7e9, obstacles=((1.0, 2.0, 0.3, 1.2), (-1.0, 0.0, 0.5, 2.0))),
    Control(
        command="start", t_wall=1.7e9, params={"dt": 0.01, "n": 4, "fast": False, "tag": "a b"}
    ),
]


def header(kind: int, robot: int = 3, step: int = 1, t: float = 0.5, t_wall: float = 1.0):
    return [WIRE_VERSION, kind, robot, step, t, t_wall]


def raw(*items: object) -> bytes:
    return msgpack.packb(list(items), use_bin_type=True)


def reason_of(data: bytes, kind: type, key: str | None = None) -> str:
    with pytest.raises(WireError) as ei:
        decode(data, kind, key)
    return ei.value.reason


# ------------------------------------------------------------------------ keys


def test_keys_layout() -> None:
    assert K.pose(3) == "zenform/run42/robot/3/pose"
    assert K.odom(0) == "zenform/run42/robot/0/odom"
    assert K.cmd(12) == "zenform/run42/robot/12/cmd"
    assert K.telemetry(9999) == "zenform/run42/robot/9999/telemetry"
    assert K.alive(5) == "zenform/run42/robot/5/alive"
    assert K.leader() == "zenform/run42/leader/state"
    assert K.clock() == "zenform/run42/world/clock"
    assert K.obstacles() == "zenform/run42/world/obstacles"
    assert K.slots() == "zenform/run42/world/slots"
    assert K.control() == "zenform/run42/world/control"
    assert K.all_poses() == "zenform/run42/**/robot/*/pose"
    assert K.plain_poses() == "zenform/run42/robot/*/pose"
    assert K.cell_pose(3, (2, -1)) == "zenform/run42/cell/2/-1/robot/3/pose"
    assert K.cell_poses((-4, 0)) == "zenform/run42/cell/-4/0/robot/*/pose"
    assert K.robot_of(K.cell_pose(3, (2, -1))) == 3
    for bad in (
        "cell/02/1/robot/3/pose",
        "cell/-0/1/robot/3/pose",
        "cell/x/1/robot/3/pose",
        "cell/1/robot/3/pose",
        "cell/1/2/robot/3/odom",
    ):
        assert K.robot_of(f"zenform/run42/{bad}") is None, bad
    assert K.all_cmds() == "zenform/run42/robot/*/cmd"
    assert K.all_telemetry() == "zenform/run42/robot/*/telemetry"
    assert K.all_alive() == "zenform/run42/robot/*/alive"
    assert K.all_odom() == "zenform/run42/robot/*/odom"
    assert K.everything() == "zenform/run42/**"
    assert Keys.for_run("run-7.b") == Keys("zenform/run-7.b")


@pytest.mark.parametrize(
    "ns", ["", "zenform/", "/zenform", "a//b", "zen*", "a/**", "a/$*", "a/b?", "a#b", "a b", 5]
)
def test_keys_bad_namespace(ns: object) -> None:
    with pytest.raises(ValueError, match="namespace"):
        Keys(ns)  # type: ignore[arg-type]


@pytest.mark.parametrize("run", ["", "a/b", "*", "x y"])
def test_keys_bad_run_id(run: str) -> None:
    with pytest.raises(ValueError, match="run id"):
        Keys.for_run(run)


@pytest.mark.parametrize("i", [-1, 10000, True, 1.0, "3"])
def test_keys_bad_robot_index(i: object) -> None:
    with pytest.raises(ValueError, match="robot id"):
        K.pose(i)  # type: ignore[arg-type]


def test_keys_accept_numpy_ints() -> None:
    assert K.pose(np.int64(4)) == "zenform/run42/robot/4/pose"  # type: ignore[arg-type]


def test_robot_of() -> None:
    for i in (0, 7, 42, 9999):
        for key in (K.pose(i), K.odom(i), K.cmd(i), K.telemetry(i), K.alive(i)):
            assert K.robot_of(key) == i
            assert robot_id_in_key(key) == i
    for bad in (
        "zenform/run42/robot/07/pose",  # not canonical
        "zenform/run42/robot/10000/pose",
        "zenform/run42/robot/-1/pose",
        "zenform/run42/robot/x/pose",
        "zenform/run42/robot/*/pose",
        "zenform/run42/robot/3/other",
        "zenform/run42/robot/3/pose/extra",
        "zenform/run42/leader/state",
        "zenform/other/robot/3/pose",  # another namespace
        "zenform/run42/robot/٣/pose",  # a non-ASCII digit
    ):
        assert K.robot_of(bad) is None, bad
    assert robot_id_in_key("zenform/other/robot/3/pose") == 3
    assert robot_id_in_key("zenform/run42/world/clock") is None


# ------------------------------------------------------------------ round trips


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg: wire._Message) -> None:
    data = encode(msg)
    assert len(data) < 200
    assert decode(data, type(msg)) == msg
    arr = msgpack.unpackb(data)
    assert arr[:2] == [WIRE_VERSION, type(msg).KIND]
    assert len(arr) == 6 + len(type(msg).BODY)


def test_pose_layout_is_a_compact_array() -> None:
    p = SAMPLES[0]
    assert msgpack.unpackb(encode(p)) == [1, 1, 3, 7, 0.07, 1.7e9, 1.0, -2.0, 0.5, 0.0, 0.0, -1]


def test_a_pose_without_velocities_still_decodes_and_one_short_of_them_does_not() -> None:
    # senders written before v, w joined the pose send 3 body fields (docs/wire.md)
    old = msgpack.packb([1, 1, 3, 7, 0.07, 1.7e9, 1.0, -2.0, 0.5])
    p = decode(old, Pose)
    assert (p.x, p.y, p.theta, p.v, p.w) == (1.0, -2.0, 0.5, 0.0, 0.0)
    full = decode(msgpack.packb([1, 1, 3, 7, 0.07, 1.7e9, 1.0, -2.0, 0.5, 0.8, -0.1]), Pose)
    assert (full.v, full.w, full.seq) == (0.8, -0.1, wire.NO_SEQ)  # and those before seq did
    seq = decode(msgpack.packb([1, 1, 3, 7, 0.07, 1.7e9, 1.0, -2.0, 0.5, 0.8, -0.1, 41]), Pose)
    assert seq == dataclasses.replace(full, seq=41)
    for body in ([1.0, -2.0], [1.0, -2.0, 0.5, 0.8], [1.0, -2.0, 0.5, 0.8, 0.1, 2, 3]):
        with pytest.raises(WireError) as e:
            decode(msgpack.packb([1, 1, 3, 7, 0.07, 1.7e9, *body]), Pose)
        assert e.value.reason == "shape"


def test_encode_stamps_wall_time() -> None:
    m = decode(encode(Clock(step=0, t=0.0, running=False)), Clock)
    assert m.t_wall is not None and abs(m.t_wall - __import__("time").time()) < 5.0


def test_encode_coerces_numpy_scalars() -> None:
    m = Pose(
        robot=np.int64(2), step=np.int32(3), t=np.float32(0.5), x=np.float64(1.5), y=1, theta=0
    )
    d = decode(encode(m), Pose)
    assert (d.robot, d.step, d.t, d.x, d.y, d.theta) == (2, 3, 0.5, 1.5, 1.0, 0.0)
    assert type(d.y) is float
    c = decode(encode(Clock(step=0, t=0, running=np.bool_(True), t_wall=1.0)), Clock)
    assert c.running is True
    tel = Telemetry(robot=1, step=0, t=0, values={"a": np.float32(1.5), "b": np.bool_(False)})
    assert decode(encode(tel), Telemetry).values == {"a": 1.5, "b": False}


def test_encode_validates() -> None:
    with pytest.raises(WireError, match=r"Pose\.x") as ei:
        encode(Pose(robot=1, step=0, t=0.0, x=math.nan, y=0.0, theta=0.0))
    assert ei.value.reason == "nonfinite"
    with pytest.raises(WireError, match=r"Pose\.robot"):
        encode(Pose(robot=-1, step=0, t=0.0, x=0.0, y=0.0, theta=0.0))
    with pytest.raises(WireError, match=r"Clock\.running"):
        encode(Clock(step=0, t=0.0, running=1))  # type: ignore[arg-type]
    with pytest.raises(WireError, match="does not match key"):
        encode(SAMPLES[0], key=K.pose(4))
    assert encode(SAMPLES[0], key=K.pose(3)) == encode(SAMPLES[0])
    with pytest.raises(WireError, match="wire message"):
        encode(object())  # type: ignore[arg-type]


def test_largest_messages_fit_the_payload_limit() -> None:
    params = {f"k{i}": "x" * 256 for i in range(64)}  # ~17 KiB: fine
    encode(Control(command="c", params=params))
    obs = Obstacles(
        step=0, t=0, obstacles=tuple((1.0, 2.0, 0.3, 1.2) for _ in range(MAX_OBSTACLES))
    )
    assert len(encode(obs)) < MAX_PAYLOAD


def test_decode_rejects_non_class_kind() -> None:
    with pytest.raises(WireError, match="expected_kind"):
        decode(encode(SAMPLES[0]), int)  # type: ignore[type-var]


# ------------------------------------------------------ every validation branch


BAD_PAYLOADS: list[tuple[str, bytes, type, str]] = [
    ("oversize", b"\x00" * (MAX_PAYLOAD + 1), Pose, "oversize"),
    ("empty", b"", Pose, "malformed"),
    ("garbage", b"\xc1\xc1", Pose, "malformed"),
    ("truncated", encode(SAMPLES[0])[:-3], Pose, "malformed"),
    ("trailing bytes", encode(SAMPLES[0]) + b"\x00", Pose, "malformed"),
    ("not an array", msgpack.packb({"x": 1}), Pose, "malformed"),
    ("scalar", msgpack.packb(5), Pose, "malformed"),
    ("one element", raw(1), Pose, "malformed"),
    ("binary", msgpack.packb([1, 1, b"x"], use_bin_type=True), Pose, "malformed"),
    ("ext", msgpack.packb([1, msgpack.ExtType(5, b"ab")]), Pose, "malformed"),
    ("non-str map key", msgpack.packb([1, 5, 1, 0, 0.0, 0.0, {1: 2}]), Telemetry, "malformed"),
    ("long string", raw(1, 7, -1, 0, 0.0, 0.0, "x" * 300, {}), Control, "malformed"),
    ("version 2", raw(2, *header(1)[1:], 0.0, 0.0, 0.0), Pose, "version"),
    ("version float", raw(1.0, *header(1)[1:], 0.0, 0.0, 0.0), Pose, "version"),
    ("version str", raw("1", *header(1)[1:], 0.0, 0.0, 0.0), Pose, "version"),
    ("version bool", raw(True, *header(1)[1:], 0.0, 0.0, 0.0), Pose, "version"),
    ("other kind", encode(SAMPLES[1]), Pose, "kind"),
    ("unknown kind", raw(*header(99), 0.0), Pose, "kind"),
    ("kind float", raw(*header(1.0), 0.0, 0.0, 0.0), Pose, "kind"),  # type: ignore[arg-type]
    ("kind bool", raw(*header(True), 0.0, 0.0, 0.0), Pose, "kind"),  # type: ignore[arg-type]
    ("too few fields", raw(*header(1), 0.0, 0.0), Pose, "shape"),
    ("too many fields", raw(*header(1), 0.0, 0.0, 0.0, 0.0), Pose, "shape"),
    ("robot bool", raw(*header(1, robot=True), 0.0, 0.0, 0.0), Pose, "type"),  # type: ignore[arg-type]
    ("robot float", raw(*header(1, robot=3.0), 0.0, 0.0, 0.0), Pose, "type"),  # type: ignore[arg-type]
    ("robot -1 for Pose", raw(*header(1, robot=-1), 0.0, 0.0, 0.0), Pose, "range"),
    ("robot 10000", raw(*header(1, robot=10000), 0.0, 0.0, 0.0), Pose, "range"),
    ("robot -2 leader", raw(*header(3, robot=-2), 0.0, 0.0, 0.0, 0.0, 0.0), LeaderState, "range"),
    ("step -1", raw(*header(1, step=-1), 0.0, 0.0, 0.0), Pose, "range"),
    ("step 2**64-1", raw(*header(1, step=2**64 - 1), 0.0, 0.0, 0.0), Pose, "range"),
    ("step float", raw(*header(1, step=1.0), 0.0, 0.0, 0.0), Pose, "type"),  # type: ignore[arg-type]
    ("t negative", raw(*header(1, t=-0.1), 0.0, 0.0, 0.0), Pose, "range"),
    ("t nan", raw(*header(1, t=math.nan), 0.0, 0.0, 0.0), Pose, "nonfinite"),
    ("t str", raw(*header(1, t="0"), 0.0, 0.0, 0.0), Pose, "type"),  # type: ignore[arg-type]
    ("t_wall inf", raw(*header(1, t_wall=math.inf), 0.0, 0.0, 0.0), Pose, "nonfinite"),
    ("t_wall None", raw(*header(1, t_wall=None), 0.0, 0.0, 0.0), Pose, "type"),  # type: ignore[arg-type]
    ("x nan", raw(*header(1), math.nan, 0.0, 0.0), Pose, "nonfinite"),
    ("y -inf", raw(*header(1), 0.0, -math.inf, 0.0), Pose, "nonfinite"),
    ("theta bool", raw(*header(1), 0.0, 0.0, True), Pose, "type"),
    ("theta None", raw(*header(1), 0.0, 0.0, None), Pose, "type"),
    ("x list", raw(*header(1), [0.0], 0.0, 0.0), Pose, "type"),
    ("v str", raw(*header(2), "0.1", 0.0, 1.0, 0.0, 0.0, 0.0, False), Command, "type"),
    (
        "t_sense_wall nan",
        raw(*header(2), 0.1, 0.0, math.nan, 0.0, 0.0, 0.0, False),
        Command,
        "nonfinite",
    ),
    (
        "leader w inf",
        raw(*header(3, robot=-1), 0.0, 0.0, 0.0, 0.0, math.inf),
        LeaderState,
        "nonfinite",
    ),
    ("running int", raw(*header(4, robot=-1), 1), Clock, "type"),
    ("running None", raw(*header(4, robot=-1), None), Clock, "type"),
    ("telemetry list", raw(*header(5), [1, 2]), Telemetry, "type"),
    ("telemetry too big", raw(*header(5), {f"k{i}": 1 for i in range(65)}), Telemetry, "malformed"),
    ("telemetry bad key", raw(*header(5), {"a b": 1.0}), Telemetry, "range"),
    ("telemetry empty key", raw(*header(5), {"": 1.0}), Telemetry, "range"),
    ("telemetry str value", raw(*header(5), {"a": "x"}), Telemetry, "type"),
    ("telemetry nested", raw(*header(5), {"a": {"b": 1}}), Telemetry, "type"),
    ("telemetry nan", raw(*header(5), {"a": math.nan}), Telemetry, "nonfinite"),
    ("telemetry big int", raw(*header(5), {"a": 2**64 - 1}), Telemetry, "range"),
    ("obstacles map", raw(*header(6, robot=-1), {"a": 1}), Obstacles, "type"),
    ("obstacle not array", raw(*header(6, robot=-1), [1.0]), Obstacles, "type"),
    ("obstacle 3 numbers", raw(*header(6, robot=-1), [[0.0, 0.0, 1.0]]), Obstacles, "shape"),
    (
        "obstacle nan",
        raw(*header(6, robot=-1), [[math.nan, 0.0, 0.3, 1.0]]),
        Obstacles,
        "nonfinite",
    ),
    ("obstacle r 0", raw(*header(6, robot=-1), [[0.0, 0.0, 0.0, 1.0]]), Obstacles, "range"),
    ("obstacle R <= r", raw(*header(6, robot=-1), [[0.0, 0.0, 1.0, 1.0]]), Obstacles, "range"),
    ("obstacle bool", raw(*header(6, robot=-1), [[0.0, False, 0.3, 1.0]]), Obstacles, "type"),
    ("control command int", raw(*header(7, robot=-1), 5, {}), Control, "type"),
    ("control command empty", raw(*header(7, robot=-1), "", {}), Control, "range"),
    ("control command bad", raw(*header(7, robot=-1), "st op", {}), Control, "range"),
    ("control params list", raw(*header(7, robot=-1), "stop", []), Control, "type"),
    ("control param list", raw(*header(7, robot=-1), "stop", {"a": [1]}), Control, "type"),
    ("control param inf", raw(*header(7, robot=-1), "stop", {"a": math.inf}), Control, "nonfinite"),
    ("control param None", raw(*header(7, robot=-1), "stop", {"a": None}), Control, "type"),
]


@pytest.mark.parametrize(
    ("data", "kind", "reason"), [b[1:] for b in BAD_PAYLOADS], ids=[b[0] for b in BAD_PAYLOADS]
)
def test_decode_rejects(data: bytes, kind: type, reason: str) -> None:
    assert reason_of(data, kind) == reason
    c = DropCounter()
    assert safe_decode(data, kind, None, c) is None
    assert c.snapshot() == {reason: 1} and c.accepted == 0


def test_error_names_field_and_value() -> None:
    with pytest.raises(WireError) as ei:
        decode(raw(*header(1), 0.0, math.inf, 0.0), Pose)
    assert "Pose.y" in str(ei.value) and "inf" in str(ei.value)
    assert ei.value.field == "Pose.y"
    with pytest.raises(WireError, match=r"Telemetry.values\['a'\] = 'x'"):
        decode(raw(*header(5), {"a": "x"}), Telemetry)
    with pytest.raises(WireError, match=r"Obstacles.obstacles\[1\].R = 0.1"):
        decode(raw(*header(6, robot=-1), [[0, 0, 0.3, 1], [0, 0, 0.3, 0.1]]), Obstacles)
    with pytest.raises(WireError, match=r"version = 2"):
        decode(raw(2, 1), Pose)


def test_int_accepted_where_float_expected() -> None:
    p = decode(raw(*header(1, t=0), 1, 2, 3), Pose)  # type: ignore[arg-type]
    assert (p.t, p.x, p.y, p.theta) == (0.0, 1.0, 2.0, 3.0) and type(p.x) is float


def test_non_robot_kinds_accept_minus_one_and_robot_ids() -> None:
    for robot in (-1, 0, 9999):
        assert decode(raw(*header(4, robot=robot), True), Clock).robot == robot


def test_non_bytes_payload() -> None:
    c = DropCounter()
    assert safe_decode("abc", Pose, None, c) is None  # type: ignore[arg-type]
    assert c["malformed"] == 1
    assert decode(bytearray(encode(SAMPLES[0])), Pose) == SAMPLES[0]
    assert decode(memoryview(encode(SAMPLES[0])), Pose) == SAMPLES[0]


def test_key_id_check() -> None:
    data = encode(SAMPLES[0])  # robot 3
    assert decode(data, Pose, K.pose(3)) == SAMPLES[0]
    assert decode(data, Pose, K.odom(3)) == SAMPLES[0]
    assert decode(data, Pose, "zenform/other/robot/3/pose") == SAMPLES[0]
    for key in (K.pose(4), "zenform/run42/robot/03/pose", "zenform/run42/robot/x/pose"):
        assert reason_of(data, Pose, key) == "id_mismatch", key
    cmd = encode(SAMPLES[1])
    assert reason_of(cmd, Command, K.cmd(0)) == "id_mismatch"
    # non-robot keys carry no id to compare
    assert decode(encode(SAMPLES[3]), Clock, K.clock()) == SAMPLES[3]
    with pytest.raises(WireError, match="does not match key"):
        decode(data, Pose, K.pose(4))


def test_telemetry_and_obstacle_bounds() -> None:
    vals = {f"k{i}": i for i in range(MAX_TELEMETRY_ITEMS)}
    assert decode(encode(Telemetry(robot=0, step=0, t=0, values=vals)), Telemetry).values == vals
    too_many = {f"k{i}": i for i in range(MAX_TELEMETRY_ITEMS + 1)}
    with pytest.raises(WireError, match="at most 64 items"):
        encode(Telemetry(robot=0, step=0, t=0, values=too_many))
    obs = [[0.0, 0.0, 0.3, 1.0]] * (MAX_OBSTACLES + 1)
    assert reason_of(raw(*header(6, robot=-1), obs), Obstacles) == "malformed"  # unpack limit
    with pytest.raises(WireError, match="at most 1024 entries"):
        encode(Obstacles(step=0, t=0, obstacles=obs))  # type: ignore[arg-type]


def test_drop_counter() -> None:
    c = DropCounter()
    good = encode(SAMPLES[0])
    assert safe_decode(good, Pose, K.pose(3), c) == SAMPLES[0]
    assert safe_decode(good, Pose, K.pose(4), c) is None
    assert safe_decode(b"\xc1", Pose, None, c) is None
    assert safe_decode(good, Command, None, c) is None
    assert safe_decode(good, Pose, K.pose(5), c) is None
    assert c.accepted == 1 and c.total == 4
    assert c.snapshot() == {"id_mismatch": 2, "malformed": 1, "kind": 1}
    assert c["oversize"] == 0 and "does not match" in (c.last_error or "")
    assert "accepted=1" in repr(c)
    assert safe_decode(good, Pose) == SAMPLES[0]  # counter optional


def test_safe_decode_counts_internal_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*a: object) -> None:
        raise RuntimeError("bug")

    monkeypatch.setattr(wire, "_unpack", boom)
    c = DropCounter()
    assert safe_decode(b"x", Pose, None, c) is None
    assert c.snapshot() == {"internal": 1}


# ---------------------------------------------------------------------- fuzzing

FUZZ = settings(
    max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None
)
ALL_KINDS = list(wire.KINDS.values())
ROBOT_KEYS = st.sampled_from([K.pose(3), K.cmd(4), K.telemetry(0), K.odom(9999), K.clock(), None])

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.binary(max_size=8),
)
values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=4), inner, max_size=4)
    ),
    max_leaves=6,
)


def _assert_counted(data: bytes, kind: type, key: str | None) -> None:
    c = DropCounter()
    msg = safe_decode(data, kind, key, c)
    assert c["internal"] == 0, c.last_error
    if msg is None:
        assert c.total == 1 and c.accepted == 0
        assert set(c.snapshot()) <= set(wire.REASONS)
    else:
        assert c.total == 0 and c.accepted == 1
        assert isinstance(msg, kind)
        assert decode(encode(msg), kind) == msg  # anything accepted re-encodes


@FUZZ
@given(data=st.binary(max_size=64), kind=st.sampled_from(ALL_KINDS), key=ROBOT_KEYS)
def test_fuzz_random_bytes(data: bytes, kind: type, key: str | None) -> None:
    _assert_counted(data, kind, key)


@FUZZ
@given(obj=values, kind=st.sampled_from(ALL_KINDS), key=ROBOT_KEYS)
def test_fuzz_random_msgpack(obj: object, kind: type, key: str | None) -> None:
    _assert_counted(msgpack.packb(obj, use_bin_type=True), kind, key)


@st.composite
def near_valid(draw: st.DrawFn) -> tuple[bytes, type, str | None]:
    """A valid message's array with a few fields replaced by hostile values."""
    msg = draw(st.sampled_from(SAMPLES))
    arr = msgpack.unpackb(encode(msg))
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(arr) - 1))
        arr[i] = draw(
            st.one_of(
                st.sampled_from([math.nan, math.inf, -math.inf, True, False, None, -1, 10000]),
                st.sampled_from([2**63, -(2**63), "", "x", [], {}, [math.nan], {"a": math.inf}]),
                scalars,
            )
        )
    if draw(st.booleans()):
        arr = arr[: draw(st.integers(0, len(arr)))] if draw(st.booleans()) else [*arr, 0.0]
    kind = draw(st.sampled_from([type(msg), *ALL_KINDS]))
    return msgpack.packb(arr, use_bin_type=True), kind, draw(ROBOT_KEYS)


@FUZZ
@given(case=near_valid())
def test_fuzz_near_valid(case: tuple[bytes, type, str | None]) -> None:
    _assert_counted(*case)


finite = st.floats(min_value=-1e9, max_value=1e9, allow_nan=False)


@settings(max_examples=500, deadline=None, database=None)
@given(
    robot=st.integers(0, 9999),
    step=st.integers(0, 2**63 - 1),
    t=st.floats(min_value=0, max_value=1e9),
    x=finite,
    y=finite,
    theta=finite,
    key_robot=st.integers(0, 9999),
)
def test_fuzz_pose_round_trip_and_key(
    robot: int, step: int, t: float, x: float, y: float, theta: float, key_robot: int
) -> None:
    p = Pose(robot=robot, step=step, t=t, t_wall=1.0, x=x, y=y, theta=theta)
    data = encode(p)
    assert decode(data, Pose, K.pose(robot)) == p
    c = DropCounter()
    got = safe_decode(data, Pose, K.pose(key_robot), c)
    assert (got == p) if key_robot == robot else (got is None and c["id_mismatch"] == 1)


@settings(max_examples=50, deadline=None, database=None)
@given(extra=st.integers(1, 4096))
def test_fuzz_oversize(extra: int) -> None:
    c = DropCounter()
    assert safe_decode(b"\x91" + b"\x00" * (MAX_PAYLOAD + extra), Pose, None, c) is None
    assert c.snapshot() == {"oversize": 1}


def _outcome(fn: Any, *args: Any) -> object:
    try:
        return fn(*args)
    except WireError as e:
        return e.reason


any_float = st.floats(allow_nan=True, allow_infinity=True)


@st.composite
def pose_or_command_arrays(draw: st.DrawFn) -> tuple[list[Any], type]:
    """[version, kind, header, body] of a Pose or Command with any floats,
    ints or bools in the numeric fields: valid, huge, non-finite or mistyped."""
    kind = draw(st.sampled_from([Pose, Command, wire.LeaderState]))
    num = st.one_of(any_float, st.floats(min_value=1e307, max_value=1.7e308), st.integers(-5, 5))
    n_float = sum(1 for _, check in kind.BODY if check is wire._f)
    body = [draw(num) for _ in range(n_float)]
    body += [draw(st.one_of(st.booleans(), st.integers(0, 1))) for _ in kind.BODY[n_float:]]
    robot = draw(st.one_of(st.integers(-2, 10000), st.booleans()))
    step = draw(st.one_of(st.integers(-1, 2**63 - 1), st.booleans()))
    head = [robot, step, draw(num), draw(num)]
    return [wire.WIRE_VERSION, kind.KIND, *head, *body], kind


@FUZZ
@given(case=pose_or_command_arrays(), key=ROBOT_KEYS)
def test_fast_path_agrees_with_the_field_by_field_check(
    case: tuple[list[Any], type], key: str | None
) -> None:
    arr, kind = case
    data = msgpack.packb(arr, use_bin_type=True)
    want = _outcome(wire._decode_checked, msgpack.unpackb(data), kind, key)
    got = _outcome(decode, data, kind, key)
    assert got == want
    if isinstance(got, wire._Message):  # and the fields have the checked types
        assert [type(v) for v in vars(got).values()] == [type(v) for v in vars(want).values()]


@settings(max_examples=300, deadline=None, database=None)
@given(v=finite, w=finite, ref=st.tuples(finite, finite, finite), frozen=st.booleans())
def test_fast_encode_equals_the_coercing_path(
    v: float, w: float, ref: tuple[float, float, float], frozen: bool
) -> None:
    kw = dict(robot=2, step=7, t=0.07, t_wall=5.0, v=v, w=w, t_sense_wall=4.5, frozen=frozen)
    plain = Command(**kw, ref_x=ref[0], ref_y=ref[1], ref_theta=ref[2])
    # numpy scalars are not exactly float: they take the coercing path
    numpy_typed = Command(**kw, ref_x=np.float64(ref[0]), ref_y=ref[1], ref_theta=ref[2])
    assert encode(plain) == encode(numpy_typed)
    assert decode(encode(plain), Command) == plain


def test_encode_fields_packs_what_encode_packs_and_names_a_bad_field() -> None:
    """worldsim's odometry path: the field values in wire order give encode's bytes;
    numpy scalars take the checked path (same bytes), a NaN is named."""
    vals = [3, 12, 0.12, 1765800000.5, 1.0, -2.5, 0.3, 0.0, 0.0, 5]
    want = wire.encode(
        wire.Pose(robot=3, step=12, t=0.12, t_wall=1765800000.5, x=1.0, y=-2.5, theta=0.3, seq=5)
    )
    assert wire.encode_fields(wire.Pose, vals) == want
    as_numpy = [*vals[:4], *np.array(vals[4:7]), 0.0, 0.0, np.int64(5)]
    assert wire.encode_fields(wire.Pose, as_numpy) == want
    with pytest.raises(wire.WireError, match=r"Pose\.y = nan"):
        wire.encode_fields(wire.Pose, [*vals[:5], math.nan, *vals[6:]])
    with pytest.raises(wire.WireError, match="does not match key"):
        wire.encode_fields(wire.Pose, vals, key="zenform/run/robot/4/odom")


def test_a_gap_after_a_sender_fell_silent_is_no_loss_before_it_still_is():
    g = wire.GapCounter()
    for k in range(5):
        g.see("command", 2, k)
    g.silent("command", 2, 8)  # a wait timed out on it at step 8
    g.see("command", 2, 3)  # an older one, still in the network's hold: counts nothing
    g.see("command", 2, 20)  # back at 20: 5-7 were expected and lost, 8-19 never sent
    assert g.lost == {("command", 2): 3}
    g.see("command", 2, 23)  # its silence is over: a gap is a loss again
    assert g.total() == 5
    g.silent("leader", -1, 0)
    g.see("leader", -1, 4)  # the first message of a link counts nothing either way
    g.see("leader", -1, 5)
    assert g.per_kind() == {"command": 5, "leader": 0}


def test_realtime_loss_is_counted_from_each_links_seq():
    g = wire.SeqGaps(dt=0.01)  # at most 200 messages a second on a link
    for seq in (0, 1, 2, 5, 4, 5, 6):  # 3 and 4 missing when 5 came; then 4, late, and 5 again
        g.see("pose", 1, seq, (0, 0), now=0.01 * seq)
    assert g.lost == {("pose", 1): 1}  # 3 is lost; 4 was only late
    g.see("pose", 1, 0, (0, 1))  # the same sender's count on another cell's key
    g.see("pose", 1, 3, (0, 1))
    assert g.total() == 3
    g.forget_link((0, 1))  # that cell left: what it missed meanwhile is no loss
    g.see("pose", 1, 40, (0, 1))
    g.see("pose", 1, 10, (0, 0), now=0.1)  # 7-9 lost
    g.see("pose", 1, wire.NO_SEQ, (0, 0))  # a sender that counts none: nothing
    assert g.per_kind() == {"pose": 6}


def test_one_forged_seq_moves_no_count():
    """A forged seq far ahead (more than its sender could have sent since) or
    one far behind (a restart only when the next one confirms it) changes nothing."""
    g = wire.SeqGaps(dt=0.01)  # at most 200 messages a second on a link
    for seq in range(6000):
        g.see("leader", -1, seq, now=0.01 * seq)
    g.see("leader", -1, 500_000, now=60.0)  # 200/s · (0.01 s + 1 s) at most: not its count
    g.see("leader", -1, 0, now=60.0)  # far below, once: not a restart
    g.see("leader", -1, 6000, now=60.01)
    assert g.total() == 0
    g.see("leader", -1, 6100, now=61.0)  # a real outage of a second: counted
    assert g.total() == 99
    g.see("leader", -1, 3, now=70.0)  # the leader started again: two in a row
    g.see("leader", -1, 4, now=70.01)
    g.see("leader", -1, 5, now=70.02)
    assert g.total() == 99
    g.silent("leader", -1, 0)  # it left: its next message starts afresh
    g.see("leader", -1, 0, now=80.0)
    g.see("leader", -1, 2, now=80.02)
    assert g.per_kind() == {"leader": 100}
