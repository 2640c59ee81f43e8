"""docs/wire.md against the code: every kind, field, key, start param and drop reason."""

from __future__ import annotations

import inspect
import math
import re
from dataclasses import fields

import pytest

from tests.conftest import ROOT, small_raw
from zenform.config.settings import RunSettings
from zenform.transport.wire import FUTURE, KINDS, REASONS, TOKEN, TOKEN_PARAM, WIRE_VERSION, Keys

DOC = (ROOT / "docs" / "wire.md").read_text()
README = (ROOT / "README.md").read_text()

# placeholders: values no real key of the test contains, replaced by the doc's names
_NS, _I, _CX, _CY = "NSX", 7777, -4441, 4442


def _pattern(name: str) -> str:
    """Keys.<name> written with the doc's placeholders <ns>, <i>, <cx>, <cy>."""
    method = getattr(Keys(_NS), name)
    args = []
    for p in inspect.signature(method).parameters.values():
        args.append({"i": _I, "cell": (_CX, _CY)}[p.name])
    key = method(*args)
    key = key.replace(f"{_NS}/", "<ns>/").replace(f"/{_I}/", "/<i>/")
    return key.replace(f"/{_CX}/{_CY}/", "/<cx>/<cy>/")


KEY_METHODS = [
    n
    for n, m in inspect.getmembers(Keys, inspect.isfunction)
    if not n.startswith("_") and n != "robot_of"
]


def test_every_key_method_is_covered():
    assert len(KEY_METHODS) >= 20  # pose, cell_pose, ..., everything: the list is not empty
    assert "cell_pose" in KEY_METHODS and "run_state" in KEY_METHODS


@pytest.mark.parametrize("name", KEY_METHODS)
def test_every_key_pattern_is_in_the_doc(name):
    pattern = _pattern(name)
    assert f"`{pattern}`" in DOC, f"Keys.{name}: {pattern} is not in docs/wire.md"


def test_the_cell_key_is_the_interest_key():
    assert _pattern("cell_pose") == "<ns>/cell/<cx>/<cy>/robot/<i>/pose"


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_kind_is_in_the_doc_with_its_fields_in_wire_order(kind):
    cls = KINDS[kind]
    names = [f.name for f in fields(cls)]
    # the header comes first, then the body in the order encode packs it
    assert names[:4] == ["robot", "step", "t", "t_wall"]
    assert names[4:] == [n for n, _ in cls.BODY]
    whole = f"`{cls.__name__}` = {kind}: `[{', '.join(['version', 'kind', *names])}]`"
    assert whole in DOC, f"missing from docs/wire.md: {whole}"
    row = f"| {kind} | {cls.__name__} | "
    assert row in DOC
    body = DOC.split(row, 1)[1].split("\n", 1)[0]
    at = [body.find(n) for n in names[4:]]
    assert -1 not in at and at == sorted(at), f"{cls.__name__} body fields out of order: {body}"


def test_the_version_and_header_are_in_the_doc():
    assert "[version, kind, robot, step, t, t_wall, *body]" in DOC
    assert f"| version | int | {WIRE_VERSION} " in DOC


def test_every_start_param_is_in_the_doc():
    params = [*(f.name for f in fields(RunSettings)), "wall0"]
    assert set(params) == set({**RunSettings().to_params(), "wall0": 0.0})
    for p in params:
        assert f"| `{p}` |" in DOC, f"start param {p} is not in docs/wire.md"


def test_the_start_example_has_every_param():
    example = re.search(r'`\[1, 7, -1, 0, 0\.0, [0-9.]+, "start", (\{.*?\})\]`', DOC)
    assert example is not None
    keys = set(re.findall(r'"(\w+)":', example.group(1)))
    assert keys == {*RunSettings().to_params(), "wall0", "alive"}  # a run without a token


def test_every_drop_reason_is_in_the_doc():
    for r in REASONS:
        assert f"`{r}`" in DOC, r


def test_the_bounds_the_doc_gives_are_the_codes():
    """The float bound, the start's ranges and the clock-offset bound."""
    from zenform.config.settings import BOUNDS, MAX_WALL0_SKEW
    from zenform.nodes.clocksync import MAX_OFFSET
    from zenform.transport.wire import MAX_FLOAT

    def power(x: float) -> str:  # 1e12 → 10^12, 0.001 → 0.001
        return f"10^{round(math.log10(x))}" if x >= 1e6 else f"{x:g}"

    assert f"within ±{power(MAX_FLOAT)} (`MAX_FLOAT`)" in DOC
    text = " ".join(DOC.split())
    timeouts = ("watchdog", "step_timeout", "start_timeout")
    for name, (lo, hi) in BOUNDS.items():
        if name not in timeouts:
            assert f"`{name}` {power(lo)}..{power(hi)}" in text, name
    (lo, hi), *others = {BOUNDS[n] for n in timeouts}
    assert not others, "the doc gives the three timeouts one range"
    names = ", ".join(f"`{n}`" for n in timeouts)
    assert f"{names} {power(lo)}..{power(hi)} s" in text
    assert f"`wall0` more than {power(MAX_WALL0_SKEW)} s from" in text
    assert MAX_OFFSET == 86400.0 and "more than a day from the receiver's own" in text
    from zenform.nodes.inbox import DRAIN_BUDGET, LIMIT

    assert (
        f"oldest of {LIMIT} waiting" in text and f"at most {DRAIN_BUDGET} of them per poll" in text
    )


def test_readme_points_to_the_doc_with_the_commands_field_order():
    assert "docs/wire.md" in README
    body = [n for n, _ in KINDS[2].BODY]
    shown = ", ".join(body).replace("w,", "ω,").replace("ref_theta", "ref_θ")
    assert f"Command (2): {shown}" in README


# --- what a real run sends, against the doc ---------------------------------------

NS = "zenform/wiredoc"


def _heard(tmp_path, monkeypatch, runtime: dict, agent: dict) -> tuple[list, list]:
    """Every message of a small in-memory lockstep run (key, decoded), heard
    from the hub's creation on, and worldsim's world/run replies asked mid-run."""
    import msgpack

    from zenform.config.scenario import parse_scenario
    from zenform.config.settings import RunSettings
    from zenform.nodes import inproc
    from zenform.transport.wire import decode

    raw = small_raw(n=3, duration=1.0, dt=0.05)
    raw["runtime"], raw["agent"] = runtime, agent
    heard: list = []
    replies: list = []
    spy: list = []
    create = inproc.InMemoryBus.create_hub

    def hub_with_a_spy(**kwargs):
        hub = create(**kwargs)
        bus = inproc.InMemoryBus(hub)
        bus.subscribe(f"{NS}/**", lambda key, payload: heard.append((key, payload)))
        spy.append(bus)
        return hub

    monkeypatch.setattr(inproc.InMemoryBus, "create_hub", hub_with_a_spy)

    def hook(now, world, agents, leader):
        if world.phase == "running" and world.step >= 5 and not replies:
            replies.extend(spy[0].query(Keys(NS).run_state()))

    run_inproc = inproc.run_inproc
    run_inproc(parse_scenario(raw), RunSettings(), tmp_path, namespace=NS, hook=hook)
    msgs = [(k, decode(p, KINDS[msgpack.unpackb(p)[1]], k)) for k, p in heard]
    answers = [decode(p, KINDS[7]) for p in replies]
    return msgs, answers


def _telemetry_key(k: str) -> str:
    """A summary key as the doc's table writes it (per reason, kind and link)."""
    k = re.sub(r"^lost_(\w+?)_from_\w+$", "lost_<kind>_from_<j>", k)
    k = re.sub(r"^drop_\w+$", "drop_<reason>", k)
    return re.sub(r"^lost_(?!total$)\w+$", "lost_<kind>", k)


@pytest.mark.parametrize(
    ("runtime", "agent"),
    [({}, {}), ({"interest": False}, {"predict": "law"})],
    ids=["interest", "no-interest-law"],
)
def test_every_param_and_telemetry_key_of_a_run_is_in_the_doc(
    tmp_path, monkeypatch, runtime, agent
):
    msgs, answers = _heard(tmp_path, monkeypatch, runtime, agent)
    control = [m for k, m in msgs if k == Keys(NS).control()]
    status = [m for k, m in msgs if k == Keys(NS).status()]
    start = [m for m in control if m.command == "start"]
    assert len(start) == 1 and [m.command for m in control][-1] == "stop"
    table = DOC.split("- `start`: the run begins.", 1)[1].split("- `stop`", 1)[0]
    for p in start[0].params:
        assert f"| `{p}` |" in table, f"start param {p} is not in docs/wire.md"
    for m in control:
        if m.command == "stop":
            assert set(m.params) <= {TOKEN_PARAM}, m.params
    said = DOC.split("On `<ns>/world/status`", 1)[1].split("## ", 1)[0]
    assert status, "no status message heard"
    # the last step's status is always sent: a watcher's progress reaches the end
    assert status[-1].params["step"] == status[-1].params["steps"] == 20
    for p in {p for m in status for p in m.params}:
        assert f"`{p}`" in said, f"status param {p} is not in docs/wire.md"
    # the world/run reply: the start, stamped with worldsim's step at the query
    assert answers and answers[0].command == "start" and answers[0].step > 0
    assert set(answers[0].params) == set(start[0].params)
    tel = DOC.split("- **Telemetry**", 1)[1].split("- **Obstacles**", 1)[0]
    keys = {_telemetry_key(k) for k, m in msgs if k.endswith("/telemetry") for k in m.values}
    assert {"summary", "E_x", "poses_sent"} <= keys
    if agent.get("predict") == "law":
        assert "law_corrections" in keys
    for k in keys:
        assert f"`{k}`" in tel, f"telemetry key {k} is not in docs/wire.md"
    # where zenform's agents publish their poses: under the cell with interest,
    # on the plain key without it (the key table's claim)
    poses = [k for k, m in msgs if k.endswith("/pose")]
    cell = [k for k in poses if "/cell/" in k]
    assert poses and (cell == poses if not runtime else not cell), sorted(set(poses))[:5]


def test_every_drop_reason_the_code_counts_is_in_the_doc():
    said = DOC.split("## Dropped messages", 1)[1]
    code = "\n".join(p.read_text() for p in (ROOT / "zenform").rglob("*.py"))
    counted = set(re.findall(r'\.count\(\s*"([a-z_]+)"', code)) | {FUTURE, TOKEN, *REASONS}
    assert {"stale", "fault_report", "unknown_robot"} <= counted
    for r in sorted(counted):
        assert f"`{r}`" in said, f"drop reason {r} is not in docs/wire.md"
