"""Scenario errors: every bad value is rejected quoting it and what was expected."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any


class ScenarioError(ValueError):
    """A scenario value that cannot be used; the message quotes key and value."""


def fmt(v: Any) -> str:
    """A value as the user wrote it: strings in double quotes, the rest as repr."""
    return repr(v) if not isinstance(v, str) else f'"{v}"'


def fail(key: str, value: Any, expected: str) -> ScenarioError:
    return ScenarioError(f"{key} = {fmt(value)}: expected {expected}")


def check_keys(tbl: Mapping[str, Any], where: str, allowed: Iterable[str]) -> None:
    """ScenarioError naming the first key of the table `where` not in allowed."""
    allowed = set(allowed)
    extra = sorted(set(tbl) - allowed)
    if extra:
        expected = ", ".join(sorted(allowed))
        raise ScenarioError(f"{where}.{extra[0]}: unknown key; expected {expected}")
