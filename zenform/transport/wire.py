"""Wire schema: key expressions and validated msgpack messages (pure, no I/O).

Key expressions
---------------
Every key of one run lives under a namespace ``zenform/<run-id>`` (see `Keys`),
so two runs on one Zenoh network never see each other::

    <ns>/robot/<i>/pose        agent i's published pose (for its neighbours)
    <ns>/cell/<cx>/<cy>/robot/<i>/pose   the same under its grid cell (spatial
                               interest, zenform.nodes.interest)
    <ns>/robot/<i>/odom        worldsim -> robot i, its measured pose
    <ns>/robot/<i>/cmd         agent i -> worldsim, its command (v, w)
    <ns>/robot/<i>/telemetry   agent i's telemetry
    <ns>/robot/<i>/alive       agent i's liveliness token
    <ns>/leader/state          the virtual leader's state
    <ns>/world/clock           worldsim's clock
    <ns>/world/obstacles       queryable: the obstacle list
    <ns>/world/slots           queryable: slot claiming
    <ns>/world/control         start / stop messages

Robot ids are written in canonical decimal (``7``, never ``007``), 0..9999.

Message layout
--------------
Each message is ONE msgpack array (no maps at the top level, so no field names
on the wire)::

    [version, kind, robot, step, t, t_wall, *body]

    version  int    WIRE_VERSION (1)
    kind     int    the message kind tag (Pose.KIND, ...)
    robot    int    sender robot id 0..9999, or -1 for a non-robot sender
    step     int    simulation step, >= 0
    t        float  simulation time (s), >= 0
    t_wall   float  sender's wall clock at send, time.time() (s)

    kind  class        body
    1     Pose         x, y, theta[, v, w]         (m, m, rad[, m/s, rad/s])
    2     Command      v, w, t_sense_wall,         (m/s, rad/s, s wall)
                       ref_x, ref_y, ref_theta, frozen   (tracked reference, Assumption 2)
    3     LeaderState  x, y, theta, v, w
    4     Clock        running                     (bool)
    5     Telemetry    values: {str: bool|int|float}
    6     Obstacles    obstacles: [[x, y, r, R], ...]   0 < r < R
    7     Control      command: str, params: {str: bool|int|float|str}

Pose, Command and Telemetry come from a robot (robot >= 0); the other kinds
accept robot = -1.  Floats are msgpack float64, finite and within
±MAX_FLOAT (1e12), wherever they are (header, body, telemetry values, params,
obstacles); an int is accepted where a float is expected (some encoders
shrink 0.0 to 0), a bool never is.

`decode` validates everything and raises `WireError` naming the field and the
bad value; `safe_decode` never raises on bad input and counts the drop reason
in a `DropCounter` instead.

What a receiver checks beyond the schema
----------------------------------------
* Steps from the future: a message whose step is more than `future_window`
  steps ahead of the receiver's own current step is dropped (reason
  "future"), so one message stamped 2^63 - 1 cannot be kept forever while
  every later real one is dropped as older.
* The run token: the launcher draws a random token per run and hands it to
  worldsim, the leader and the agents (``--run-token``); worldsim puts it in
  every control and status message (params["run_token"]) and receivers drop a
  control message without it (reason "token"). This keeps a stray or
  hostile "stop" on an open network from halting a run; it is no
  authentication (it travels in clear): `--secure` is the answer to a
  hostile network, where the ACL lets only worldsim publish control.
* Lost messages are counted per kind and per sender → receiver link: in
  lockstep from `step` gaps on the streams that carry exactly one message per
  step (odometry, poses, leader states and commands), in realtime from gaps
  in `seq`, each sender's count of what it published on the key (SeqGaps).
"""

from __future__ import annotations

import functools
import math
import numbers
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack

WIRE_VERSION = 1
MAX_PAYLOAD = 64 * 1024  # bytes, checked before unpacking
MAX_ROBOT_ID = 9999
NO_ROBOT = -1  # robot id of a non-robot sender (worldsim, leader, launcher)
MAX_STEP = 2**63 - 1
MAX_TELEMETRY_ITEMS = 64
MAX_PARAMS = 64
MAX_OBSTACLES = 1024
MAX_NAME_LEN = 64  # telemetry / params keys, control command
MAX_STR_LEN = 256  # string values in Control params
# Every float on the wire lies within ±MAX_FLOAT. Finite is not enough: a
# position of 1e308 overflows the first square a receiver takes of it, a time
# of 1e308 the first step it is turned into. 1e12 holds any position (m),
# speed, time (s of a run, or of time.time()) and latency (ms) with room to
# spare, and its square stays far from overflow.
MAX_FLOAT = 1e12
# A message's seq: its sender's count of the messages it published on that
# key before it (0, 1, 2, ...), so a receiver counts what it never heard;
# NO_SEQ where a sender counts none (its link's losses are then not counted).
MAX_SEQ = 2**53  # exact as a JSON number
NO_SEQ = -1
# s a message may still be on its way at the run's end, beyond the injected
# hold: a realtime receiver's open holes younger than that are no loss (SeqGaps)
SETTLE_SLACK = 0.25

_INT64 = (-(2**63), 2**63 - 1)

# Drop reasons (WireError.reason, DropCounter keys).
OVERSIZE = "oversize"  # payload longer than MAX_PAYLOAD
MALFORMED = "malformed"  # not msgpack, trailing bytes, not a top-level array
VERSION = "version"  # wrong schema version
KIND = "kind"  # another message kind than expected
SHAPE = "shape"  # wrong number of fields / entries
TYPE = "type"  # a field of the wrong type (bool is not a number)
NONFINITE = "nonfinite"  # NaN or inf
RANGE = "range"  # id, step, length or value out of its range
ID_MISMATCH = "id_mismatch"  # the message's robot id is not the key's
INTERNAL = "internal"  # an unexpected exception inside decode (a bug)
REASONS = (OVERSIZE, MALFORMED, VERSION, KIND, SHAPE, TYPE, NONFINITE, RANGE, ID_MISMATCH, INTERNAL)
# Drop reasons of the receivers' own checks (not of decode).
FUTURE = "future"  # a step too far ahead of the receiver's clock (see future_window)
TOKEN = "token"  # a control message without the run's token

FUTURE_SECONDS = 2.0  # simulation seconds a message may be ahead, times max(1, speed)
TOKEN_PARAM = "run_token"  # the params key of the run token in control messages


def future_window(dt: float, speed: float = 1.0) -> int:
    """How many steps ahead of a receiver's current step a message may be.

    FUTURE_SECONDS of simulation time, stretched by the speed in realtime
    (wall clocks of two processes agree to a fraction of a wall second, which
    is `speed` simulation seconds); in lockstep senders are at most a step
    or two ahead, so the window is only a bound on the damage of a forged
    message (it is overtaken within the window).
    """
    return max(4, math.ceil(FUTURE_SECONDS * max(1.0, speed) / dt))


def from_future(step: int, current: int, window: int, counter: DropCounter | None = None) -> bool:
    """True (and counted as FUTURE) if `step` is more than `window` ahead of `current`."""
    if step <= max(current, 0) + window:
        return False
    if counter is not None:
        counter.count(FUTURE, f"step = {step}: more than {window} ahead of {current}")
    return True


def with_token(params: Mapping[str, Any], token: str | None) -> dict[str, Any]:
    """`params` with the run token added (unchanged without one)."""
    return {**params, TOKEN_PARAM: token} if token else dict(params)


def token_ok(params: Mapping[str, Any], token: str | None, counter: DropCounter | None) -> bool:
    """A receiver's check of a control message's token (any message passes with no token set)."""
    if not token or params.get(TOKEN_PARAM) == token:
        return True
    if counter is not None:
        counter.count(TOKEN, "control message without the run token")
    return False


class WireError(ValueError):
    """A message that cannot be used; `reason` is one of REASONS, `field` the culprit."""

    def __init__(self, message: str, reason: str, field: str = ""):
        super().__init__(message)
        self.reason = reason
        self.field = field


def _fmt(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _fail(where: str, value: Any, expected: str, reason: str) -> WireError:
    return WireError(f"{where} = {_fmt(value)}: expected {expected}", reason, where)


# --------------------------------------------------------------------------- keys

_CHUNK = re.compile(r"[A-Za-z0-9_.\-]+")
ROBOT_LEAVES = ("pose", "odom", "cmd", "telemetry", "alive")


def parse_robot_id(chunk: str) -> int | None:
    """The robot id written as `chunk` in canonical decimal, or None."""
    if not (0 < len(chunk) <= 4) or not chunk.isascii() or not chunk.isdigit():
        return None
    if len(chunk) > 1 and chunk[0] == "0":
        return None
    return int(chunk)


def _check_robot_index(i: Any) -> int:
    if type(i) is int and 0 <= i <= MAX_ROBOT_ID:
        return i  # the common case, without the (slow) abstract-class check
    if isinstance(i, bool) or not isinstance(i, numbers.Integral) or not 0 <= i <= MAX_ROBOT_ID:
        raise ValueError(f"robot id = {_fmt(i)}: expected an integer in 0..{MAX_ROBOT_ID}")
    return int(i)


def robot_id_in_key(key: str) -> int | None:
    """The robot id of a concrete ``.../robot/<i>/<leaf>`` key in any namespace, or None."""
    parts = key.split("/")
    if len(parts) < 3 or parts[-3] != "robot" or parts[-1] not in ROBOT_LEAVES:
        return None
    return parse_robot_id(parts[-2])


def _is_robot_key(key: str) -> bool:
    parts = key.split("/")
    return len(parts) >= 3 and parts[-3] == "robot" and parts[-1] in ROBOT_LEAVES


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run under `namespace` (e.g. ``zenform/run42``)."""

    namespace: str

    def __post_init__(self) -> None:
        ns = self.namespace
        if not isinstance(ns, str) or not ns:
            raise ValueError(f"namespace = {_fmt(ns)}: expected a non-empty string")
        for chunk in ns.split("/"):
            if not _CHUNK.fullmatch(chunk):
                raise ValueError(
                    f"namespace = {_fmt(ns)}: chunk {chunk!r} must be non-empty "
                    "[A-Za-z0-9_.-] (no wildcards * $ ? #)"
                )

    @classmethod
    def for_run(cls, run_id: str, prefix: str = "zenform") -> Keys:
        """Keys under ``<prefix>/<run_id>``; run_id must be a single chunk."""
        if not isinstance(run_id, str) or not _CHUNK.fullmatch(run_id):
            raise ValueError(f"run id = {_fmt(run_id)}: expected one chunk of [A-Za-z0-9_.-]")
        return cls(f"{prefix}/{run_id}")

    def _robot(self, i: int, leaf: str) -> str:
        return f"{self.namespace}/robot/{_check_robot_index(i)}/{leaf}"

    def pose(self, i: int) -> str:
        return self._robot(i, "pose")

    def cell_pose(self, i: int, cell: tuple[int, int]) -> str:
        """Agent i's pose published under its grid cell (spatial interest)."""
        i = _check_robot_index(i)
        return f"{self.namespace}/cell/{int(cell[0])}/{int(cell[1])}/robot/{i}/pose"

    def cell_poses(self, cell: tuple[int, int]) -> str:
        """Every robot's pose in one grid cell."""
        return f"{self.namespace}/cell/{int(cell[0])}/{int(cell[1])}/robot/*/pose"

    def cell_poses_of(self, i: int) -> str:
        """Agent i's pose in any cell (its ACL)."""
        return f"{self.namespace}/cell/*/*/robot/{_check_robot_index(i)}/pose"

    def odom(self, i: int) -> str:
        return self._robot(i, "odom")

    def cmd(self, i: int) -> str:
        return self._robot(i, "cmd")

    def telemetry(self, i: int) -> str:
        return self._robot(i, "telemetry")

    def alive(self, i: int) -> str:
        return self._robot(i, "alive")

    def leader(self) -> str:
        return f"{self.namespace}/leader/state"

    def clock(self) -> str:
        return f"{self.namespace}/world/clock"

    def obstacles(self) -> str:
        return f"{self.namespace}/world/obstacles"

    def time(self) -> str:
        """Queryable: a Clock stamped with worldsim's wall clock (clock offsets)."""
        return f"{self.namespace}/world/time"

    def slots(self) -> str:
        return f"{self.namespace}/world/slots"

    def control(self) -> str:
        return f"{self.namespace}/world/control"

    def run_state(self) -> str:
        """Queryable: worldsim's start message while the run is on (for rejoining)."""
        return f"{self.namespace}/world/run"

    def status(self) -> str:
        """worldsim's periodic run status (progress, collisions, min distance)."""
        return f"{self.namespace}/world/status"

    def world_alive(self) -> str:
        return f"{self.namespace}/world/alive"

    def leader_alive(self) -> str:
        return f"{self.namespace}/leader/alive"

    def plain_poses(self) -> str:
        """Every pose published on robot/<i>/pose (not under a grid cell)."""
        return f"{self.namespace}/robot/*/pose"

    def all_poses(self) -> str:
        """Every robot's pose, published plain or under a grid cell."""
        return f"{self.namespace}/**/robot/*/pose"

    def all_odom(self) -> str:
        return f"{self.namespace}/robot/*/odom"

    def all_cmds(self) -> str:
        return f"{self.namespace}/robot/*/cmd"

    def all_telemetry(self) -> str:
        return f"{self.namespace}/robot/*/telemetry"

    def all_alive(self) -> str:
        return f"{self.namespace}/robot/*/alive"

    def everything(self) -> str:
        return f"{self.namespace}/**"

    def robot_of(self, key: str) -> int | None:
        """The robot id of a concrete robot key of THIS namespace, else None."""
        return _robot_of(self.namespace, key) if isinstance(key, str) else None


@functools.lru_cache(maxsize=4096)  # heard on every message: see _key_robot
def _robot_of(namespace: str, key: str) -> int | None:
    prefix = f"{namespace}/robot/"
    if not key.startswith(prefix):
        cell = f"{namespace}/cell/"
        if not key.startswith(cell):
            return None
        parts = key[len(cell) :].split("/")  # cx, cy, "robot", i, "pose"
        ok = len(parts) == 5 and parts[2] == "robot" and parts[4] == "pose"
        return parse_robot_id(parts[3]) if ok and _cell_ok(parts[0], parts[1]) else None
    rest = key[len(prefix) :].split("/")
    if len(rest) != 2 or rest[1] not in ROBOT_LEAVES:
        return None
    return parse_robot_id(rest[0])


def _cell_ok(cx: str, cy: str) -> bool:
    """Grid cell indices: canonical decimal integers, optionally negative."""
    return all(re.fullmatch(r"-?(0|[1-9][0-9]{0,8})", c) and c != "-0" for c in (cx, cy))


# ----------------------------------------------------------------------- checkers
# A checker maps (value, where, coerce) to the normalised value or raises
# WireError.  coerce=True (encode) also accepts numpy scalars and sequences;
# decode uses coerce=False: exactly the types msgpack produces.


def _is_np_bool(v: Any) -> bool:
    dt = getattr(v, "dtype", None)
    return dt is not None and getattr(dt, "kind", "") == "b" and getattr(v, "ndim", 1) == 0


def _float(
    v: Any, where: str, coerce: bool, lo: float | None = None, lo_open: bool = False
) -> float:
    if type(v) is float and -MAX_FLOAT <= v <= MAX_FLOAT and lo is None:
        return v  # the common case on every message: decided without the checks below
    if isinstance(v, bool) or _is_np_bool(v):
        raise _fail(where, v, "a number (not a bool)", TYPE)
    if isinstance(v, float):
        f = v
    elif isinstance(v, int) or (coerce and isinstance(v, numbers.Real)):
        try:
            f = float(v)
        except OverflowError:
            raise _fail(where, v, "a finite number", NONFINITE) from None
    else:
        raise _fail(where, v, "a number", TYPE)
    if not math.isfinite(f):
        raise _fail(where, v, "a finite number", NONFINITE)
    if not -MAX_FLOAT <= f <= MAX_FLOAT:
        raise _fail(where, v, f"a number within ±{MAX_FLOAT:g}", RANGE)
    if lo is not None and (f < lo or (lo_open and f == lo)):
        raise _fail(where, v, f"a number {'>' if lo_open else '>='} {lo}", RANGE)
    return f


def _int(v: Any, where: str, coerce: bool, lo: int, hi: int) -> int:
    if type(v) is int and lo <= v <= hi:
        return v  # fast path: exactly an int in range (bool is a subclass, not the type)
    if isinstance(v, bool) or _is_np_bool(v):
        raise _fail(where, v, "an integer (not a bool)", TYPE)
    if isinstance(v, int):
        i = v
    elif coerce and isinstance(v, numbers.Integral):
        i = int(v)
    else:
        raise _fail(where, v, "an integer", TYPE)
    if not lo <= i <= hi:
        raise _fail(where, v, f"an integer in {lo}..{hi}", RANGE)
    return i


def _bool(v: Any, where: str, coerce: bool) -> bool:
    if isinstance(v, bool):
        return v
    if coerce and _is_np_bool(v):
        return bool(v)
    raise _fail(where, v, "a bool", TYPE)


_NAME = re.compile(r"[A-Za-z0-9_.:/\-]+")


def _name(v: Any, where: str) -> str:
    if not isinstance(v, str):
        raise _fail(where, v, "a string", TYPE)
    if not 0 < len(v) <= MAX_NAME_LEN or not _NAME.fullmatch(v):
        raise _fail(where, v, f"1..{MAX_NAME_LEN} chars of [A-Za-z0-9_.:/-]", RANGE)
    return v


def _scalar(v: Any, where: str, coerce: bool, allow_str: bool) -> bool | int | float | str:
    if isinstance(v, bool) or (coerce and _is_np_bool(v)):
        return bool(v)
    if isinstance(v, int) or (coerce and isinstance(v, numbers.Integral)):
        return _int(v, where, coerce, *_INT64)
    if isinstance(v, float) or (coerce and isinstance(v, numbers.Real)):
        return _float(v, where, coerce)
    if allow_str and isinstance(v, str):
        if len(v) > MAX_STR_LEN:
            raise _fail(where, v, f"a string of at most {MAX_STR_LEN} chars", RANGE)
        return v
    expected = "a bool, int, float or str" if allow_str else "a bool, int or float"
    raise _fail(where, v, expected, TYPE)


def _mapping(
    v: Any, where: str, coerce: bool, max_items: int, allow_str: bool
) -> dict[str, bool | int | float | str]:
    if not (isinstance(v, dict) or (coerce and isinstance(v, Mapping))):
        raise _fail(where, v, "a map", TYPE)
    if len(v) > max_items:
        raise _fail(where, f"<{len(v)} items>", f"at most {max_items} items", RANGE)
    out: dict[str, bool | int | float | str] = {}
    for k, x in v.items():
        name = _name(k, f"{where} key")
        out[name] = _scalar(x, f"{where}[{name!r}]", coerce, allow_str)
    return out


_Obstacle = tuple[float, float, float, float]


def _obstacle_list(v: Any, where: str, coerce: bool) -> tuple[_Obstacle, ...]:
    ok_seq = isinstance(v, list) or (
        coerce and isinstance(v, Sequence) and not isinstance(v, str | bytes)
    )
    if not ok_seq:
        raise _fail(where, v, "an array of [x, y, r, R]", TYPE)
    if len(v) > MAX_OBSTACLES:
        raise _fail(where, f"<{len(v)} entries>", f"at most {MAX_OBSTACLES} entries", RANGE)
    out = []
    for k, o in enumerate(v):
        w = f"{where}[{k}]"
        ok_entry = isinstance(o, list) or (
            coerce and isinstance(o, Sequence) and not isinstance(o, str | bytes)
        )
        if not ok_entry:
            raise _fail(w, o, "an array [x, y, r, R]", TYPE)
        if len(o) != 4:
            raise _fail(w, o, "4 numbers [x, y, r, R]", SHAPE)
        x = _float(o[0], f"{w}.x", coerce)
        y = _float(o[1], f"{w}.y", coerce)
        r = _float(o[2], f"{w}.r", coerce, lo=0.0, lo_open=True)
        rng = _float(o[3], f"{w}.R", coerce)
        if rng <= r:
            raise _fail(f"{w}.R", o[3], f"a range greater than r = {r}", RANGE)
        out.append((x, y, r, rng))
    return tuple(out)


def _f(v: Any, where: str, coerce: bool) -> float:
    return _float(v, where, coerce)


def _b(v: Any, where: str, coerce: bool) -> bool:
    return _bool(v, where, coerce)


def _seq(v: Any, where: str, coerce: bool) -> int:
    return _int(v, where, coerce, NO_SEQ, MAX_SEQ)


def _telemetry_values(v: Any, where: str, coerce: bool) -> dict[str, Any]:
    return _mapping(v, where, coerce, MAX_TELEMETRY_ITEMS, allow_str=False)


def _params(v: Any, where: str, coerce: bool) -> dict[str, Any]:
    return _mapping(v, where, coerce, MAX_PARAMS, allow_str=True)


def _command_name(v: Any, where: str, coerce: bool) -> str:
    return _name(v, where)


_Checker = Callable[[Any, str, bool], Any]

# ----------------------------------------------------------------------- messages


@dataclass(frozen=True, kw_only=True)
class _Message:
    """Common header. t_wall=None: stamped with time.time() by `encode`."""

    KIND: ClassVar[int] = 0
    ROBOT_ONLY: ClassVar[bool] = False  # robot must be >= 0
    BODY: ClassVar[tuple[tuple[str, _Checker], ...]] = ()
    # how many trailing BODY fields a sender may leave out, each choice (they
    # take their defaults): fields added to a kind later, so older senders
    # still speak it
    LEAVE_OUT: ClassVar[tuple[int, ...]] = (0,)

    robot: int
    step: int
    t: float
    t_wall: float | None = None


@dataclass(frozen=True, kw_only=True)
class Pose(_Message):
    """A robot pose: on robot/<i>/pose (agent) and robot/<i>/odom (worldsim).

    v, w: the velocities the robot was driving at t (the agent's last command),
    so receivers can dead-reckon it (docs/reckoning.md); worldsim's odometry
    leaves them 0. seq: see MAX_SEQ. Optional on the wire: seq, or v, w and
    seq (a 3-field body means 0, 0, NO_SEQ).
    """

    KIND: ClassVar[int] = 1
    ROBOT_ONLY: ClassVar[bool] = True
    BODY: ClassVar[tuple[tuple[str, _Checker], ...]] = (
        ("x", _f),
        ("y", _f),
        ("theta", _f),
        ("v", _f),
        ("w", _f),
        ("seq", _seq),
    )
    LEAVE_OUT: ClassVar[tuple[int, ...]] = (0, 1, 3)

    x: float
    y: float
    theta: float
    v: float = 0.0
    w: float = 0.0
    seq: int = NO_SEQ


@dataclass(frozen=True, kw_only=True)
class Command(_Message):
    """Agent i's command; t_sense_wall: worldsim's wall time of the odom it used
    (0 when the agent had none).


    It also carries the reference pose the command tracks and whether it was
    frozen (Assumption 2), so worldsim records exactly what each command meant
    without waiting for telemetry. seq: see MAX_SEQ (optional on the wire).
    """

    KIND: ClassVar[int] = 2
    ROBOT_ONLY: ClassVar[bool] = True
    BODY: ClassVar[tuple[tuple[str, _Checker], ...]] = (
        ("v", _f),
        ("w", _f),
        ("t_sense_wall", _f),
        ("ref_x", _f),
        ("ref_y", _f),
        ("ref_theta", _f),
        ("frozen", _b),
        ("seq", _seq),
    )
    LEAVE_OUT: ClassVar[tuple[int, ...]] = (0, 1)

    v: float
    w: float
    t_sense_wall: float
    ref_x: float = 0.0
    ref_y: float = 0.0
    ref_theta: float = 0.0
    frozen: bool = False
    seq: int = NO_SEQ


@dataclass(frozen=True, kw_only=True)
class LeaderState(_Message):
    """The virtual leader's pose and velocities; seq: see MAX_SEQ (optional on the wire)."""

    KIND: ClassVar[int] = 3
    BODY: ClassVar[tuple[tuple[str, _Checker], ...]] = (
        ("x", _f),
        ("y", _f),
        ("theta", _f),
        ("v", _f),
        ("w", _f),
        ("seq", _seq),
    )
    LEAVE_OUT: ClassVar[tuple[int, ...]] = (0, 1)

    robot: int = NO_ROBOT
    x: float
    y: float
    theta: float
    v: float
    w: float
    seq: int = NO_SEQ


@dataclass(frozen=True, kw_only=True)
class Clock(_Message):
    """Worldsim's clock: the header's step and t, and whether it is running."""

    KIND: ClassVar[int] = 4
    BODY: ClassVar[tuple[tuple[str, _Checker], ...]] = (("running", _b),)

    robot: int = NO_ROBOT
    running: bool


@dataclass(frozen=True, kw_only=True)
class Telemetry(_Message):
    """A small flat map of numbers and flags (at most MAX_TELEMETRY_ITEMS)."""

    KIND: ClassVar[int] = 5
    ROBOT_ONLY: ClassVar[bool] = True
    BODY: ClassVar[tuple[tuple[str, _Checker], ...]] = (("values", _telemetry_values),)

    values: dict[str, bool | int | float] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class Obstacles(_Message):
    """Circular obstacles (x, y, r, R): centre, collision radius, APF range (m)."""

    KIND: ClassVar[int] = 6
    BODY: ClassVar[tuple[tuple[str, _Checker], ...]] = (("obstacles", _obstacle_list),)

    robot: int = NO_ROBOT
    obstacles: tuple[tuple[float, float, float, float], ...] = ()


@dataclass(frozen=True, kw_only=True)
class Control(_Message):
    """A run-control message such as "start" / "stop" with a few parameters."""

    KIND: ClassVar[int] = 7
    BODY: ClassVar[tuple[tuple[str, _Checker], ...]] = (
        ("command", _command_name),
        ("params", _params),
    )

    robot: int = NO_ROBOT
    step: int = 0
    t: float = 0.0
    command: str
    params: dict[str, bool | int | float | str] = field(default_factory=dict)


Message = Pose | Command | LeaderState | Clock | Telemetry | Obstacles | Control
KINDS: dict[int, type[_Message]] = {
    c.KIND: c for c in (Pose, Command, LeaderState, Clock, Telemetry, Obstacles, Control)
}
_HEADER_LEN = 6

M = TypeVar("M", bound=_Message)


@dataclass(frozen=True)
class _FastLayout:
    """A kind whose body is floats, then bools, then at most a seq (Pose,
    Command, LeaderState, Clock): a message of exactly the expected Python
    types, in range and finite, every field given, is valid as it stands,
    which one pass of type checks decides. Anything else takes the full
    field-by-field path (which names the culprit).
    """

    names: tuple[str, ...]  # robot, step, t, t_wall, *body
    types: tuple[type, ...]
    float_end: int  # fields [2:float_end] are the floats
    robot_lo: int
    kind: int  # the class's KIND
    seq: bool  # the last field is a seq


_RANK = {_f: (0, float), _b: (1, bool), _seq: (2, int)}


def _fast_layout(cls: type[_Message]) -> _FastLayout | None:
    ranked = [_RANK.get(check) for _, check in cls.BODY]
    if None in ranked or ranked != sorted(ranked, key=lambda r: r[0]):  # type: ignore[arg-type, return-value]
        return None
    kinds = [r[1] for r in ranked]  # type: ignore[index]
    n_float = sum(k is float for k in kinds)
    if kinds.count(int) > 1:
        return None
    return _FastLayout(
        names=("robot", "step", "t", "t_wall", *(name for name, _ in cls.BODY)),
        types=(int, int, float, float, *kinds),
        float_end=4 + n_float,
        robot_lo=0 if cls.ROBOT_ONLY else NO_ROBOT,
        kind=cls.KIND,
        seq=bool(kinds) and kinds[-1] is int,
    )


_FAST: dict[type[_Message], _FastLayout] = {
    c: lay for c in KINDS.values() if (lay := _fast_layout(c)) is not None
}


def _fast_ok(vals: list[Any], lay: _FastLayout) -> bool:
    """True if vals (robot, step, t, t_wall, *body) are valid as they stand.

    The floats are checked through their Euclidean norm (one C call): NaN or
    ±inf anywhere makes it fail the bound, and a norm within ±MAX_FLOAT
    bounds every float; a norm beyond it from floats each within only sends
    the message down the full path, which accepts it.
    """
    return (
        tuple(map(type, vals)) == lay.types
        and lay.robot_lo <= vals[0] <= MAX_ROBOT_ID
        and 0 <= vals[1] <= MAX_STEP
        and vals[2] >= 0.0
        and math.hypot(*vals[2 : lay.float_end]) <= MAX_FLOAT
        and (not lay.seq or NO_SEQ <= vals[-1] <= MAX_SEQ)
    )


def _kind_name(k: Any) -> str:
    c = KINDS.get(k) if isinstance(k, int) and not isinstance(k, bool) else None
    return f"{k} ({c.__name__})" if c else _fmt(k)


def _header(cls: type[_Message], robot: Any, step: Any, t: Any, t_wall: Any, coerce: bool):
    n = cls.__name__
    lo = 0 if cls.ROBOT_ONLY else NO_ROBOT
    return (
        _int(robot, f"{n}.robot", coerce, lo, MAX_ROBOT_ID),
        _int(step, f"{n}.step", coerce, 0, MAX_STEP),
        _float(t, f"{n}.t", coerce, lo=0.0),
        _float(t_wall, f"{n}.t_wall", coerce),
    )


# cached: a run has a few keys, each heard many times; the bound only guards
# against a flood of made-up ones
@functools.lru_cache(maxsize=4096)
def _key_robot(key: str) -> int | None:
    """The robot id a key names; -1 for a robot key without a valid id, None
    for a key that is not a robot key."""
    if not _is_robot_key(key):
        return None
    kid = robot_id_in_key(key)
    return -1 if kid is None else kid


def _check_key(cls: type[_Message], robot: int, key: str | None) -> None:
    if key is None:
        return
    if not isinstance(key, str):
        raise _fail("key", key, "a string", TYPE)
    kid = _key_robot(key)
    if kid is None:
        return
    if kid < 0 or kid != robot:
        raise WireError(
            f"{cls.__name__}.robot = {robot}: does not match key {_fmt(key)}", ID_MISMATCH, "robot"
        )


def encode(msg: _Message, *, key: str | None = None) -> bytes:
    """Validate `msg` (like decode does) and pack it; raises WireError.

    A None t_wall is stamped with time.time(). numpy scalars are accepted.
    If `key` is given, the message's robot id must match it.
    """
    cls = type(msg)
    if KINDS.get(getattr(cls, "KIND", None)) is not cls:
        raise _fail("message", msg, "a wire message (Pose, Command, ...)", TYPE)
    lay = _FAST.get(cls)
    if lay is not None:
        d = msg.__dict__
        vals = [d[name] for name in lay.names]
        if vals[3] is None:
            vals[3] = time.time()
        if _fast_ok(vals, lay):  # a few dozen bytes: no size check needed
            _check_key(cls, vals[0], key)
            return msgpack.packb([WIRE_VERSION, cls.KIND, *vals], use_bin_type=True)
    t_wall = time.time() if msg.t_wall is None else msg.t_wall
    head = _header(cls, msg.robot, msg.step, msg.t, t_wall, True)
    _check_key(cls, head[0], key)
    body = []
    for name, check in cls.BODY:
        v = check(getattr(msg, name), f"{cls.__name__}.{name}", True)
        if isinstance(v, tuple):  # obstacles: msgpack packs tuples as arrays anyway
            v = [list(o) for o in v]
        body.append(v)
    data = msgpack.packb([WIRE_VERSION, cls.KIND, *head, *body], use_bin_type=True)
    if len(data) > MAX_PAYLOAD:
        size = f"<{len(data)} bytes>"
        raise _fail(f"{cls.__name__} payload", size, f"at most {MAX_PAYLOAD} bytes", OVERSIZE)
    return data


def fitted(x: Any) -> Any:
    """x within the wire's ±MAX_FLOAT where it is a float beyond it (anything
    else as it is: NaN is still refused). A sender's own figure can be driven
    past the bound by what a hostile sender stamped (a law output from a forged
    leader state of 1e12); sent at the bound, where any base clamps it anyway,
    it costs the sender nothing, where encode's refusal cost it its life."""
    if isinstance(x, float) and not -MAX_FLOAT <= x <= MAX_FLOAT and x == x:
        return math.copysign(MAX_FLOAT, x)  # numpy's float64 is a float too
    return x


def encode_fields(cls: type[_Message], vals: list[Any], *, key: str | None = None) -> bytes:
    """encode(cls(...)) from the field values in wire order (robot, step, t,
    t_wall, *body, every optional field given), without building the message:
    the hot publishers' path (a node's own messages), whose floats beyond
    ±MAX_FLOAT are sent at the bound (`fitted`). Values that are not exactly
    the wire's types and valid as they stand go through the message class
    and encode(), which names what is wrong."""
    lay = _FAST[cls]
    if len(vals) == len(lay.names) and _fast_ok(vals, lay):
        _check_key(cls, vals[0], key)
        return msgpack.packb([WIRE_VERSION, cls.KIND, *vals], use_bin_type=True)
    vals = [fitted(v) for v in vals]
    return encode(cls(**dict(zip(lay.names, vals, strict=True))), key=key)


# unpackb has no max_buffer_size (only Unpacker has): _unpack's length check is
# that limit, and the max_*_len bound every container and string.
_UNPACK_LIMITS: dict[str, Any] = {
    "raw": False,
    "strict_map_key": True,
    "use_list": True,
    "max_array_len": MAX_OBSTACLES,
    "max_map_len": max(MAX_TELEMETRY_ITEMS, MAX_PARAMS),
    "max_str_len": MAX_STR_LEN,
    "max_bin_len": 0,
    "max_ext_len": 0,
}


def _unpack(data: Any) -> Any:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise _fail("payload", data, "bytes", MALFORMED)
    n = len(data) if not isinstance(data, memoryview) else data.nbytes
    if n > MAX_PAYLOAD:
        raise _fail("payload", f"<{n} bytes>", f"at most {MAX_PAYLOAD} bytes", OVERSIZE)
    try:
        return msgpack.unpackb(data, **_UNPACK_LIMITS)
    except Exception as e:  # msgpack raises ValueError, ExtraData, FormatError, StackError...
        raise WireError(
            f"payload = <{n} bytes>: not one well-formed msgpack value ({type(e).__name__}: "
            f"{_fmt(str(e))})",
            MALFORMED,
            "payload",
        ) from None


def decode(data: bytes, expected_kind: type[M], key: str | None = None) -> M:
    """Unpack and validate one message of `expected_kind`; raises WireError.

    If `key` is a robot key (``.../robot/<i>/<leaf>``) the message's robot id
    must be i.
    """
    cls = expected_kind
    if KINDS.get(getattr(cls, "KIND", None)) is not cls:
        raise _fail("expected_kind", cls, "a wire message class", TYPE)
    lay = _FAST.get(cls)
    if lay is not None and (msg := _decode_bytes_fast(data, lay, cls, key)) is not None:
        return msg
    return _decode_checked(_unpack(data), cls, key)


def _decode_bytes_fast(data: Any, lay: _FastLayout, cls: type[M], key: Any) -> M | None:
    """The message if `data` are the bytes of a valid message of a _FastLayout
    kind as it stands (exactly the wire's types, the optional fields given),
    else None, and _decode_checked then says what is wrong.

    One frame, not three: every node decodes every message it hears, and on
    this machine each function a message passes through costs its cache
    misses after the node's sleep between ticks (docs/performance.md, "The agent's tick")."""
    if type(data) is not bytes or len(data) > MAX_PAYLOAD:
        return None
    try:
        # msgpack's own limits (each container and string at most the buffer's
        # length, here ≤ MAX_PAYLOAD) are enough: what comes out is then
        # checked type for type, and parsing _UNPACK_LIMITS' keywords costs
        # more than the unpacking of a pose
        arr = msgpack.unpackb(data)
    except Exception:
        return None
    if (
        type(arr) is not list
        or len(arr) != len(lay.names) + 2
        or type(arr[0]) is not int
        or arr[0] != WIRE_VERSION
        or type(arr[1]) is not int
        or arr[1] != lay.kind
    ):
        return None
    vals = arr[2:]
    if not _fast_ok(vals, lay):
        return None
    if key is not None:
        if type(key) is not str:
            return None
        kid = _key_robot(key)
        if kid is not None and kid != vals[0]:
            return None
    msg = object.__new__(cls)  # the fields are valid: skip the frozen __init__
    msg.__dict__.update(zip(lay.names, vals, strict=True))
    return msg


def _decode_checked(arr: Any, cls: type[M], key: str | None) -> M:
    """Field-by-field validation of an unpacked message; raises WireError naming the field."""
    if not isinstance(arr, list) or len(arr) < 2:
        raise _fail("payload", arr, "an array [version, kind, ...]", MALFORMED)
    version, kind = arr[0], arr[1]
    if type(version) is not int or version != WIRE_VERSION:
        raise _fail("version", version, f"{WIRE_VERSION}", VERSION)
    if type(kind) is not int or kind != cls.KIND:
        raise WireError(
            f"kind = {_kind_name(kind)}: expected {cls.KIND} ({cls.__name__})", KIND, "kind"
        )
    want = _HEADER_LEN + len(cls.BODY)
    allowed = sorted(want - n for n in cls.LEAVE_OUT)
    if len(arr) not in allowed:  # only the choices LEAVE_OUT names
        expected = " or ".join(map(str, allowed)) + " fields"
        raise _fail(f"{cls.__name__} fields", f"<{len(arr)} fields>", expected, SHAPE)
    robot, step, t, t_wall = _header(cls, *arr[2:_HEADER_LEN], False)
    body = {
        name: check(arr[_HEADER_LEN + k], f"{cls.__name__}.{name}", False)
        for k, (name, check) in enumerate(cls.BODY)
        if _HEADER_LEN + k < len(arr)
    }
    _check_key(cls, robot, key)
    return cls(robot=robot, step=step, t=t, t_wall=t_wall, **body)


def wire_values(values: Mapping[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """A sender's telemetry values that the wire carries, and the names of those
    it would refuse (a float beyond ±MAX_FLOAT or not finite, an int beyond
    int64): figures computed from what a hostile neighbour sent must cost the
    telemetry those figures, never the process (encode raises)."""
    kept: dict[str, Any] = {}
    left: list[str] = []
    for k, v in values.items():
        try:
            kept[k] = _scalar(v, k, True, allow_str=False)  # the receivers' own check
        except WireError:
            left.append(k)
    return kept, left


# ------------------------------------------------------------------------ drops


class DropCounter:
    """Thread-safe counts of dropped messages per reason, plus accepted ones."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self.accepted = 0
        self.last_error: str | None = None

    def count(self, reason: str, message: str | None = None) -> None:
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + 1
            if message is not None:
                self.last_error = message

    def ok(self) -> None:
        with self._lock:
            self.accepted += 1

    def __getitem__(self, reason: str) -> int:
        return self._counts.get(reason, 0)

    @property
    def total(self) -> int:
        """Number of dropped messages, all reasons."""
        with self._lock:
            return sum(self._counts.values())

    def snapshot(self) -> dict[str, int]:
        """A copy of the per-reason counts (only reasons seen)."""
        with self._lock:
            return dict(self._counts)

    def __repr__(self) -> str:
        return f"DropCounter(accepted={self.accepted}, dropped={self.snapshot()})"


def safe_decode(
    data: bytes, kind: type[M], key: str | None = None, counter: DropCounter | None = None
) -> M | None:
    """decode(), but a bad message is counted in `counter` and gives None."""
    lay = _FAST.get(kind)
    if lay is not None and (msg := _decode_bytes_fast(data, lay, kind, key)) is not None:
        if counter is not None:
            counter.ok()
        return msg
    try:
        msg = decode(data, kind, key)
    except WireError as e:
        if counter is not None:
            counter.count(e.reason, str(e))
        return None
    except Exception as e:  # a bug in decode; never let it reach a zenoh thread
        if counter is not None:
            counter.count(INTERNAL, f"{type(e).__name__}: {e}")
        return None
    if counter is not None:
        counter.ok()
    return msg


class GapCounter:
    """Messages lost on streams of one message per step, counted from step gaps.

    `see(kind, sender, step)` for every message used; a step more than one
    past the newest seen of that (kind, sender) counts the steps between as
    lost, an older or repeated one counts nothing (the gap it fills was
    counted: reordering shows as loss). The first message of a link sets its
    start, so a receiver that joined late counts nothing it never expected.
    `resumes` marks a step where the link starts afresh (see there); `silent` a
    step from which its sender may have sent nothing (see there).
    """

    def __init__(self) -> None:
        self._last: dict[tuple[str, int], int] = {}
        self.lost: dict[tuple[str, int], int] = {}
        self._resumes: dict[tuple[str, int], list[int]] = {}
        self._silent: dict[tuple[str, int], int] = {}

    def resumes(self, kind: str, sender: int, step: int) -> None:
        """The link starts afresh at `step`, whenever a message at or past it is
        seen: the steps before it were never sent here (spatial interest routes a
        pose only while it is near), those from it on still count. Marked on
        arrival, seen after the impairment's hold, so several may be pending."""
        self._resumes.setdefault((kind, sender), []).append(step)

    def silent(self, kind: str, sender: int, step: int) -> None:
        """Its sender may have sent nothing from `step` until its next message: a
        lockstep wait timed out on it there (stopped, killed, or a step worldsim
        skipped it on). The gap its next message leaves from `step` on is not
        counted; the steps before `step` still are."""
        k = (kind, sender)
        self._silent[k] = min(step, self._silent.get(k, step))

    def see(self, kind: str, sender: int, step: int) -> None:
        k = (kind, sender)
        last = self._last.get(k)
        if self._resumes:
            marks = self._resumes.get(k)
            if marks and step >= marks[0]:
                start = max(s for s in marks if s <= step)
                marks[:] = [s for s in marks if s > step]
                if last is not None and last < start - 1:
                    last = start - 1
        if last is None or step > last:
            self._last[k] = step
            gap = 0 if last is None else step - last - 1
            hush = self._silent.get(k) if self._silent else None
            if hush is not None and step >= hush:  # sent after its silence
                del self._silent[k]
                gap = min(gap, max(0, hush - last - 1)) if last is not None else 0
            if gap > 0:
                self.lost[k] = self.lost.get(k, 0) + gap

    def per_kind(self) -> dict[str, int]:
        """Lost messages per kind, 0 for a kind heard without loss."""
        out: dict[str, int] = {k[0]: 0 for k in self._last}
        for (kind, _), n in self.lost.items():
            out[kind] += n
        return out

    def total(self) -> int:
        return sum(self.lost.values())

    def per_link(self, receiver: str) -> dict[str, int]:
        """Lost messages per link, named as link_name names them."""
        return {
            link_name(kind, sender_name(kind, j), receiver): n for (kind, j), n in self.lost.items()
        }


def sender_name(kind: str, sender: int) -> str:
    """Who sends a kind: a robot's id; "world" for odometry, "leader" for its state."""
    if sender != NO_ROBOT:
        return str(sender)
    return "leader" if kind == "leader" else "world"


def link_name(kind: str, sender: str, receiver: str) -> str:
    """A link of latency.json and metrics.json, between two sender_names:
    "pose:2->5", "odom:world->5", "command:3->world", "leader:leader->world"."""
    return f"{kind}:{sender}->{receiver}"


class SeqGaps(GapCounter):
    """Realtime's losses: messages its senders numbered (seq, MAX_SEQ) and this
    receiver never used, counted per (kind, sender) as GapCounter counts them.

    A sender numbers what it publishes on each key, so a link is (kind, sender,
    link): the link is the key where one sender publishes on several (its
    pose's grid cell under spatial interest), None otherwise. `see` a message
    when it is used, after the impairment, with the receiver's wall clock:

    * a seq more than one past the newest of its link counts those between as
      lost (in transport, by the impairment, or pushed out of a full receive
      ring before it was read), and remembers them as holes (up to HOLES);
    * an older one that fills a hole takes it back (it was late, not lost);
      any other older or repeated one counts nothing;
    * a hole younger than `undecided` s (the network's longest likely hold)
      may still be filled: `settle` at the end and `forget_link` take those
      back, as their messages may still have been on their way;
    * a gap larger than its sender could have sent since the link's newest
      (max_rate a wall second, plus one second of slack) is no sender's count
      (a forged one): the message is not counted and moves nothing;
    * two in a row far below the newest (RESTART) are a sender that started
      again: the link starts afresh, uncounted (one alone moves nothing).

    `forget_link` when the receiver stops or starts hearing a key (a cell),
    `silent` when its sender left: their next messages start afresh. A
    message without a seq (NO_SEQ, an outside sender's) counts nothing.
    """

    RESTART = 1000  # messages: more than any reordering holds back
    HOLES = 512  # per link: the late ones a reordering may still bring

    def __init__(self, dt: float, hold: float = 0.0) -> None:
        """dt: the run's physics step, no stream of which is faster (worldsim's
        odometry); hold: the network's longest likely hold (s)."""
        super().__init__()
        self.dt = dt
        self.max_rate = self.rate(1.0)
        self.undecided = SETTLE_SLACK + hold
        self._seq: dict[tuple[str, int, Any], tuple[int, float]] = {}  # newest, when
        self._holes: dict[tuple[str, int, Any], dict[int, float]] = {}  # seq → when
        self._low: dict[tuple[str, int, Any], int] = {}

    def rate(self, speed: float) -> float:
        """Messages per wall second one link can carry at most: twice the
        physics rate at `speed` (set max_rate to it when the run's speed is known)."""
        return 2.0 / self.dt * max(1.0, speed)

    def see(self, kind: str, sender: int, seq: int, link: Any = None, now: float = 0.0) -> None:
        """A message's seq, used on `link`; now: the receiver's wall clock (s)."""
        if seq < 0:
            return
        k = (kind, sender, link)
        self._last[(kind, sender)] = 0  # heard: per_kind lists it
        got = self._seq.get(k)
        if got is None:
            self._seq[k] = (seq, now)
            return
        last, then = got
        if seq > last:
            gap = seq - last - 1
            if gap > self.max_rate * (max(0.0, now - then) + 1.0):
                return  # more than its sender could have sent: not its count
            self._seq[k] = (seq, now)
            self._low.pop(k, None)
            if gap:
                self.lost[(kind, sender)] = self.lost.get((kind, sender), 0) + gap
                holes = self._holes.setdefault(k, {})
                if gap <= self.HOLES:
                    holes.update(dict.fromkeys(range(last + 1, seq), now))
                if len(holes) > self.HOLES:  # the oldest can no longer come: lost
                    for old in sorted(holes)[: len(holes) - self.HOLES]:
                        del holes[old]
        elif seq in self._holes.get(k, ()):
            del self._holes[k][seq]  # late, not lost
            self.lost[(kind, sender)] -= 1
        elif seq < last - self.RESTART:
            low = self._low.get(k)
            if low is not None and low < seq <= low + self.RESTART:
                self._forget(k)  # a second one: its sender started again
                self._seq[k] = (seq, now)
            else:
                self._low[k] = seq

    def _take_back(self, k: tuple[str, int, Any], now: float) -> None:
        """The link's holes younger than `undecided`: no loss, undecided."""
        holes = self._holes.get(k)
        young = [s for s, at in holes.items() if now - at < self.undecided] if holes else []
        for s in young:
            del holes[s]  # type: ignore[index]
        if young:
            self.lost[(k[0], k[1])] -= len(young)

    def settle(self, now: float) -> None:
        """At the end: what may still be on its way is no loss."""
        for k in list(self._holes):
            self._take_back(k, now)

    def _forget(self, k: tuple[str, int, Any], now: float | None = None) -> None:
        if now is not None:  # a late one can no longer fill them: undecided ones go
            self._take_back(k, now)
        self._seq.pop(k, None)
        self._low.pop(k, None)
        self._holes.pop(k, None)

    def silent(self, kind: str, sender: int, step: int) -> None:
        """Its sender left (or a lockstep wait timed out on it): start afresh."""
        for k in [k for k in self._seq if k[0] == kind and k[1] == sender]:
            self._forget(k)

    def forget_link(self, link: Any, now: float | None = None) -> None:
        """The receiver stops (or starts) hearing this link's key; now: its wall
        clock, to take back the holes a late message could still have filled."""
        for k in [k for k in self._seq if k[2] == link]:
            self._forget(k, now)
