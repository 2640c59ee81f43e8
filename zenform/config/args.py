"""The command-line flags that name a scenario, shared by every job that reads one.

Here, not beside the node programs' flags (zenform/nodes/program.py): the jobs
that need no network (`zenform simulate`, `zenform report`, sweeps of the
reference) take the same flags without importing Zenoh (tests/test_layout.py).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path


def add_set_arg(p: argparse.ArgumentParser, help_text: str) -> None:
    """--set KEY=VALUE scenario overrides, collected in `overrides`."""
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help_text
    )


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    """The scenario file and its --set overrides (load_scenario's two arguments)."""
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    add_set_arg(
        p,
        "override a scenario value, e.g. --set control.c2=0.4, an array's element by its "
        "index: --set obstacles.1.radius=0.4 (repeatable)",
    )


def seconds(text: str) -> float:
    """An argparse type: a finite number of seconds > 0, or an error quoting it."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f'"{text}": expected a finite number of seconds > 0')
    return v


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1, or an error quoting it."""
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f'"{text}": expected an integer >= 1')
    return v
