"""docs/wire.md against the code: every kind, field, key, start param and drop reason."""

from __future__ import annotations

import inspect
import re
from dataclasses import fields

import pytest

from tests.conftest import ROOT
from zenform.config.settings import RunSettings
from zenform.transport.wire import KINDS, REASONS, WIRE_VERSION, Keys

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
    assert keys == {*RunSettings().to_params(), "wall0"}


def test_every_drop_reason_is_in_the_doc():
    for r in REASONS:
        assert f"`{r}`" in DOC, r


def test_readme_points_to_the_doc_with_the_commands_field_order():
    assert "docs/wire.md" in README
    body = [n for n, _ in KINDS[2].BODY]
    shown = ", ".join(body).replace("w,", "ω,").replace("ref_theta", "ref_θ")
    assert f"Command (2): {shown}" in README
