"""The agent program: one robot, one process."""

from __future__ import annotations

import argparse
import sys
import time

from launch.proc import add_node_args, open_node_bus, stop_on_signals


def add_args(p: argparse.ArgumentParser) -> None:
    add_node_args(p)
    p.add_argument(
        "--robot",
        type=int,
        default=None,
        help="robot id 0..N-1 (default: claim a free slot from worldsim)",
    )

    p.add_argument(
        "--ready-timeout",
        type=float,
        default=60.0,
        help="give up if worldsim does not answer within this many seconds",
    )


def main(ns: argparse.Namespace) -> int:
    from zenform.agent_node import AgentNode, claim_slot
    from zenform.node import RunSettings
    from zenform.runloop import serve
    from zenform.scenario import load_scenario
    from zenform.wire import Keys

    sc = load_scenario(ns.scenario, ns.overrides)
    if ns.secure is not None and ns.robot is None and ns.identity is None:
        print("agent: --secure needs --robot (the certificate is per robot)", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    bus = open_node_bus(ns, f"agent-{ns.robot}", ns.ready_timeout)
    viz = None
    if ns.rerun_id and (ns.rerun_save or ns.rerun_connect):
        from zenform.rerun_log import open_logger  # only then: rerun is heavy

        viz = open_logger(ns.rerun_id, ns.rerun_save, ns.rerun_connect)
    robot = ns.robot
    if robot is None:  # an identical replica: ask worldsim which robot to be
        try:
            robot = claim_slot(bus, Keys(ns.namespace), timeout=ns.ready_timeout)
        except (TimeoutError, RuntimeError) as exc:
            print(f"agent: {exc}", file=sys.stderr)
            bus.close()
            return 1
        print(f"agent: claimed robot {robot}", file=sys.stderr, flush=True)
    node = AgentNode(bus, Keys(ns.namespace), sc, robot, RunSettings(), viz=viz)

    try:
        deadline = time.monotonic() + ns.ready_timeout
        while not node.start(obstacle_timeout=1.0):
            if stop.is_set() or time.monotonic() > deadline:
                print(f"agent {ns.robot}: worldsim did not answer", file=sys.stderr)
                return 1
        serve(
            node,
            stop,
            period=node.tick_period,
            anchor=node.anchor,
            finished=lambda: node.stopped,
            stats=node.stats,
        )
        if node.stopped:
            time.sleep(0.3)  # let Zenoh flush the end-of-run summary before the session goes
    finally:
        node.close()
        bus.close()
    return 0
