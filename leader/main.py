"""The leader program: publishes the virtual leader's state."""

from __future__ import annotations

import argparse

from zenform.config.scenario import load_scenario
from zenform.config.settings import RunSettings
from zenform.nodes.leader import LeaderNode
from zenform.nodes.program import add_node_args, open_node_bus, open_viz, run_node, stop_on_signals
from zenform.transport.wire import Keys
from zenform.transport.zenoh_bus import ZenohConfig


def add_args(p: argparse.ArgumentParser) -> None:
    add_node_args(p)


def identity(ns: argparse.Namespace) -> str:
    return "leader"


def main(conf: ZenohConfig, ns: argparse.Namespace) -> int:
    sc = load_scenario(ns.scenario, ns.overrides)
    stop = stop_on_signals()
    bus = open_node_bus(ns, conf)
    # the run's settings arrive in worldsim's start message; these are placeholders
    node = LeaderNode(
        bus, Keys(ns.namespace), sc, RunSettings(), viz=open_viz(ns), run_token=ns.run_token
    )
    node.start()
    return run_node(
        node, bus, stop, period=node.tick_period, anchor=node.anchor, finished=lambda: node.stopped
    )
