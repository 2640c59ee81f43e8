"""The leader program: publishes the virtual leader's state."""

from __future__ import annotations

import argparse

from launch.proc import add_node_args, open_node_bus, stop_on_signals


def add_args(p: argparse.ArgumentParser) -> None:
    add_node_args(p)


def main(ns: argparse.Namespace) -> int:
    from zenform.leader_node import LeaderNode
    from zenform.node import RunSettings
    from zenform.runloop import serve
    from zenform.scenario import load_scenario
    from zenform.wire import Keys

    sc = load_scenario(ns.scenario, ns.overrides)
    stop = stop_on_signals()
    bus = open_node_bus(ns, "leader")
    from zenform.rerun_log import open_logger

    viz = open_logger(ns.rerun_id, ns.rerun_save, ns.rerun_connect)
    node = LeaderNode(bus, Keys(ns.namespace), sc, RunSettings(), viz=viz)
    try:
        node.start()
        serve(
            node,
            stop,
            period=node.tick_period,
            anchor=node.anchor,
            finished=lambda: node.stopped,
        )
    finally:
        node.close()
        bus.close()
    return 0
