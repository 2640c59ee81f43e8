"""The `zenform` console script: one entry point, one subcommand per job.

This is the one place that knows every program: each subcommand is a
`(help, add_args, handler)` row, the node programs' rows taken from their
packages (agent, worldsim, leader), whose `__main__` runs the same code.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import os
import sys
from collections.abc import Callable, Sequence

from launch.blas import single_threaded_blas
from zenform.config.errors import ScenarioError
from zenform.console import console, error

Handler = Callable[[argparse.Namespace], int]
AddArgs = Callable[[argparse.ArgumentParser], None]


def _node_program(package: str) -> tuple[AddArgs, Handler]:
    """A node program's args and handler: main(conf, ns) handed its Zenoh config.
    Both import on use: the jobs without a network never import Zenoh."""

    def add(p: argparse.ArgumentParser) -> None:
        importlib.import_module(f"{package}.main").add_args(p)

    def run(ns: argparse.Namespace) -> int:
        from zenform.nodes.program import run_main
        from zenform.transport.zenoh_bus import ONE_THREAD_RUNTIME

        mod = importlib.import_module(f"{package}.main")
        runtime = getattr(mod, "RUNTIME", ONE_THREAD_RUNTIME)  # worldsim's: tx on its own thread
        return run_main(mod.main, ns, mod.identity, runtime=runtime)

    return add, run


def _launcher(module: str, add: str, fn: str) -> tuple[AddArgs, Handler]:
    """A subcommand of the launcher's own modules, imported on use (rich, matplotlib...)."""

    def add_args(p: argparse.ArgumentParser) -> None:
        getattr(importlib.import_module(module), add)(p)

    def run(ns: argparse.Namespace) -> int:
        return int(getattr(importlib.import_module(module), fn)(ns))

    return add_args, run


# name: (help, (add_args, handler))
COMMANDS: dict[str, tuple[str, tuple[AddArgs, Handler]]] = {
    "simulate": (
        "run the scenario centrally (the reference simulator)",
        _launcher("launch.offline", "add_simulate_args", "simulate"),
    ),
    "report": (
        "rebuild metrics.json and report.png from a result folder",
        _launcher("launch.offline", "add_report_args", "report"),
    ),
    "run": (
        "run distributed: router, worldsim, leader, one process per agent",
        _launcher("launch.main", "add_run_args", "run"),
    ),
    "agents": (
        "start agents here for a run whose router is elsewhere",
        _launcher("launch.main", "add_agents_args", "agents"),
    ),
    "router": ("a standalone Zenoh router", _launcher("launch.main", "add_router_args", "router")),
    "agent": ("one robot's agent process", _node_program("agent")),
    "worldsim": (
        "the world: ground truth, clock, watchdog, recording",
        _node_program("worldsim"),
    ),
    "leader": ("the virtual leader", _node_program("leader")),
    "sweep": (
        "parameter sweep: a scenario over a grid of values × seeds",
        _launcher("launch.sweep", "add_args", "main"),
    ),
    "secure": (
        "create TLS certificates, credentials and ACL for a run",
        _launcher("launch.secure", "add_args", "main"),
    ),
}


# the jobs without a network, whose exit the console script hastens (main)
QUICK_EXIT = frozenset({"simulate", "report"})


class _Version(argparse.Action):
    """--version, computed when asked for (it asks git: zenform/outputs/provenance.py)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: object) -> None:
        super().__init__(
            option_strings,
            dest=argparse.SUPPRESS,
            default=argparse.SUPPRESS,
            nargs=0,
            help="print zenform's version and source commit, and Python's, Zenoh's and numpy's",
        )

    def __call__(self, parser: argparse.ArgumentParser, *_: object) -> None:
        from zenform.outputs.provenance import version_line

        print(version_line())  # on stdout, as argparse's own version action prints
        parser.exit()


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; given `only`, the other subcommands are listed without their
    arguments (adding them imports their programs: 0.06 s of `zenform simulate`)."""
    parser = argparse.ArgumentParser(
        prog="zenform", description="Formation control of unicycle robots over Eclipse Zenoh."
    )
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_, (add_args, _)) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if only is None or name == only:
            add_args(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The console script `zenform` (argv None: sys.argv's, the process then
    ends), or a command line given in-process (tests)."""
    # Before any subcommand's module imports numpy, and inherited by every
    # process this one starts (launch/blas.py).
    single_threaded_blas(os.environ)
    args = list(sys.argv[1:] if argv is None else argv)
    ns = build_parser(args[0] if args and args[0] in COMMANDS else None).parse_args(args)
    ns.argv = args  # the command line, for a launcher that runs itself again (launch.proc)
    try:
        return COMMANDS[ns.command][1][1](ns)
    except (ScenarioError, ValueError) as exc:  # a bad flag or value: one line, no traceback
        error(str(exc))
        return 2
    except KeyboardInterrupt:
        console.print("[yellow]interrupted[/yellow]")
        return 130
    finally:
        if argv is None and ns.command in QUICK_EXIT:
            # the console script exits next: the interpreter's last collections
            # would walk every object only to free it, 35 ms of `zenform
            # simulate`'s 50 ms exit (docs/performance.md, "the exit"). Frozen,
            # they are skipped: an object in a reference cycle is then never
            # finalized, which these jobs leave nothing to (every file they
            # write is closed before they return)
            gc.freeze()


if __name__ == "__main__":
    sys.exit(main())
