"""The agent program: one robot, one process."""

from __future__ import annotations

import argparse
import sys
import time

from zenform.config.args import seconds
from zenform.config.scenario import load_scenario
from zenform.config.settings import RunSettings
from zenform.nodes.agent import AgentNode, SlotsFull, claim_slot
from zenform.nodes.program import add_node_args, open_node_bus, open_viz, run_node, stop_on_signals
from zenform.transport.base import BusClosedError
from zenform.transport.wire import Keys
from zenform.transport.zenoh_bus import ZenohConfig


def add_args(p: argparse.ArgumentParser) -> None:
    add_node_args(p)
    p.add_argument(
        "--robot",
        type=int,
        default=None,
        help="robot id 0..N-1 (default: claim a free slot from worldsim; "
        "when every slot is taken, exit 0: a surplus replica)",
    )
    p.add_argument(
        "--ready-timeout",
        type=seconds,
        default=60.0,
        help="give up if worldsim does not answer within this many seconds",
    )


def identity(ns: argparse.Namespace) -> str:
    """This process's identity in --secure DIR: its robot's (run_main asks
    before main runs, so a secured agent without a robot is refused here)."""
    if ns.robot is None and ns.secure is not None and ns.identity is None:
        raise ValueError(
            "--secure needs --robot (the certificates are per robot, so a secured "
            "agent cannot claim a slot); expected --robot I, or --identity NAME"
        )
    return f"agent-{ns.robot}"


def main(conf: ZenohConfig, ns: argparse.Namespace) -> int:
    sc = load_scenario(ns.scenario, ns.overrides)
    stop = stop_on_signals()
    bus = open_node_bus(ns, conf, ns.ready_timeout)
    robot = ns.robot
    if robot is None:  # an identical replica: ask worldsim which robot to be
        try:
            robot = claim_slot(bus, Keys(ns.namespace), timeout=ns.ready_timeout)
        except (TimeoutError, BusClosedError) as exc:
            print(f"agent: {exc}", file=sys.stderr)
            bus.close()
            return 1
        except SlotsFull as exc:  # a surplus replica
            # (docker compose --scale agent=20 on 15 robots) has nothing to do: not a failure
            print(f"agent: {exc}; a surplus agent, exiting", file=sys.stderr, flush=True)
            bus.close()
            return 0
        print(f"agent: claimed robot {robot}", file=sys.stderr, flush=True)
    # the run's settings arrive in worldsim's start message; these are placeholders
    node = AgentNode(
        bus,
        Keys(ns.namespace),
        sc,
        robot,
        RunSettings(),
        viz=open_viz(ns),
        run_token=ns.run_token,
    )
    deadline = time.monotonic() + ns.ready_timeout
    while not node.start(obstacle_timeout=1.0):
        if stop.is_set() or time.monotonic() > deadline:
            print(f"agent {robot}: worldsim did not answer", file=sys.stderr)
            node.close()
            bus.close()
            return 1

    def flush() -> None:
        if node.stopped:
            time.sleep(0.3)  # let Zenoh flush the end-of-run summary before the session goes

    return run_node(
        node,
        bus,
        stop,
        period=node.tick_period,
        anchor=node.anchor,
        finished=lambda: node.stopped,
        stats=node.stats,
        after=flush,
    )
