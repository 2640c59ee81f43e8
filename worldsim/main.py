"""The worldsim program: integrates every robot, owns the clock, records."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from zenform.config.errors import ScenarioError
from zenform.config.faults import PROCESS_KINDS
from zenform.config.scenario import Scenario, load_scenario
from zenform.nodes.program import (
    add_node_args,
    add_run_settings_args,
    open_node_bus,
    open_viz,
    parse_robots,
    run_node,
    settings_from_args,
    stop_on_signals,
)
from zenform.nodes.world import WorldNode
from zenform.outputs.provenance import PROVENANCE, PROVENANCE_WRITTEN_ENV, write_provenance
from zenform.outputs.results import prepare_out
from zenform.transport.wire import Keys
from zenform.transport.zenoh_bus import QUERYABLE_RUNTIME, ZenohConfig

# worldsim answers the run's queries: its sending keeps a Zenoh runtime thread of
# its own (zenoh_bus.QUERYABLE_RUNTIME)
RUNTIME = QUERYABLE_RUNTIME


def add_args(p: argparse.ArgumentParser) -> None:
    add_node_args(p)
    add_run_settings_args(p)
    p.add_argument("--out", type=Path, required=True, help="result folder")
    p.add_argument("--robots", default=None, help="robots expected, e.g. 0-14 (default all)")
    p.add_argument("--no-report", action="store_true", help="skip report.png")
    p.add_argument(
        "--force",
        action="store_true",
        help="clear an earlier run's results from --out first (docker compose reuses its volume)",
    )
    p.add_argument(
        "--external-faults",
        action="store_true",
        help="a program of yours carries out the scenario's process faults and reports "
        "them (docs/wire.md, Control); without it a worldsim no launcher started "
        "refuses them: nobody would carry them out. Give it --run-token too: "
        "reports without the token are then dropped, else anyone's are taken",
    )


def refuse_unowned_faults(sc: Scenario) -> None:
    """A worldsim alone (docker compose): nobody owns the processes, so a
    scenario's process faults would never happen; the run is refused naming them."""
    faults = enumerate(sc.faults)
    names = [f"faults[{n}] {f.describe()}" for n, f in faults if f.kind in PROCESS_KINDS]
    if names:
        raise ScenarioError(
            f"{'; '.join(names)}: a process fault is carried out by the program that runs "
            "the processes (zenform run, or --transport memory), and this worldsim was "
            "started alone (docker compose), where nobody does; remove it, or pass "
            "--external-faults if a program of yours carries them out and reports them"
        )


def identity(ns: argparse.Namespace) -> str:
    return "worldsim"


def main(conf: ZenohConfig, ns: argparse.Namespace) -> int:
    sc = load_scenario(ns.scenario, ns.overrides)
    expected = set(parse_robots(ns.robots, sc.n_robots)) if ns.robots else None
    settings = settings_from_args(ns)
    launched = bool(os.environ.get(PROVENANCE_WRITTEN_ENV))  # the launcher prepared --out
    executor = launched or ns.external_faults
    if not executor:
        refuse_unowned_faults(sc)
    if not launched:
        # A hand-made run owns its folder as `zenform run` does: an earlier run's
        # record/ chunks or run.rrd must not pass for this one's.
        prepare_out(ns.out, ns.force, scenario=ns.scenario)
    stop = stop_on_signals()
    bus = open_node_bus(ns, conf)
    viz = open_viz(ns)
    node = WorldNode(
        bus,
        Keys(ns.namespace),
        sc,
        settings,
        ns.out,
        expected=expected,
        report=not ns.no_report,
        viz=viz,
        run_token=ns.run_token,
        executor=executor,
    )

    if not launched:  # no launcher wrote it
        try:
            write_provenance(ns.out, sys.orig_argv)
        except OSError as exc:  # the run does not need it
            print(f"worldsim: {ns.out / PROVENANCE} not written ({exc})", file=sys.stderr)

    def keep_recording() -> None:
        if not node.done:  # the wind-down itself was cut short: keep what was recorded
            node.recorder.close()
            if viz is not None:
                viz.close()

    node.start(time.time())
    return run_node(
        node,
        bus,
        stop,
        period=node.tick_period,
        anchor=lambda: node.wall0,
        finished=lambda: node.done,
        on_stop=node.stop,
        after=keep_recording,
    )
