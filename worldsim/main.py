"""The worldsim program: integrates every robot, owns the clock, records."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from launch.proc import (
    add_node_args,
    add_run_settings_args,
    open_node_bus,
    parse_robots,
    settings_from_args,
    stop_on_signals,
)


def add_args(p: argparse.ArgumentParser) -> None:
    add_node_args(p)
    add_run_settings_args(p, "--run-mode")
    p.add_argument("--out", type=Path, required=True, help="result folder")
    p.add_argument("--robots", default=None, help="robots expected, e.g. 0-14 (default all)")
    p.add_argument("--no-report", action="store_true", help="skip report.png")


def main(ns: argparse.Namespace) -> int:
    from zenform.runloop import serve
    from zenform.scenario import load_scenario
    from zenform.wire import Keys
    from zenform.world_node import WorldNode

    sc = load_scenario(ns.scenario, ns.overrides)
    expected = set(parse_robots(ns.robots, sc.n_robots)) if ns.robots else None
    stop = stop_on_signals()
    bus = open_node_bus(ns, "worldsim")
    from zenform.rerun_log import open_logger

    viz = open_logger(ns.rerun_id, ns.rerun_save, ns.rerun_connect)
    node = WorldNode(
        bus,
        Keys(ns.namespace),
        sc,
        settings_from_args(ns),
        ns.out,
        expected=expected,
        report=not ns.no_report,
        viz=viz,
    )

    try:
        node.start(time.time())
        serve(
            node,
            stop,
            period=node.tick_period,
            anchor=lambda: node.wall0,
            finished=lambda: node.done,
            on_stop=node.stop,
        )
        if not node.done:  # the wind-down itself was cut short: keep what was recorded
            node.recorder.close()
            if viz is not None:
                viz.close()
    finally:
        node.close()
        bus.close()
    return 0
