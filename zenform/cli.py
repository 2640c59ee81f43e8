"""The `zenform` console script: one entry point, one subcommand per job.

Each subcommand's work lives in a typed `main_*` function handed ready
arguments, so the thin `python -m agent|leader|worldsim|launch` packages and
the tests call the very same code.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from zenform.scenario import ScenarioError, load_scenario


class _Console:
    """rich's Console, made on first use: agent processes never print a table,
    and rich is a few MB of every agent's memory otherwise."""

    _real: Any = None

    def get(self) -> Any:
        if _Console._real is None:
            from rich.console import Console

            _Console._real = Console(stderr=True)
        return _Console._real

    def __getattr__(self, name: str) -> Any:
        return getattr(self.get(), name)


console: Any = _Console()

Handler = Callable[[argparse.Namespace], int]


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    add_set_arg(p, "override a scenario value, e.g. --set control.c2=0.4 (repeatable)")


def add_set_arg(p: argparse.ArgumentParser, help_text: str) -> None:
    """--set KEY=VALUE scenario overrides, collected in `overrides`."""
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help_text
    )


def metrics_table(metrics: Mapping[str, Any], title: str) -> Any:
    from rich.table import Table

    table = Table(title=title, show_header=True, header_style="bold")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k in sorted(metrics):
        v = metrics[k]
        if isinstance(v, Mapping):
            continue
        table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    return table


def progress_bar() -> Any:
    from rich.progress import (
        BarColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console.get(),
        transient=False,
    )


# --- simulate -------------------------------------------------------------


def _simulate_args(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p)
    p.add_argument("--out", type=Path, default=Path("runs/simulate"), help="result folder")
    p.add_argument("--log-every", type=int, default=1, help="record every k-th step")
    p.add_argument(
        "--pairs", choices=["auto", "dense", "verlet"], default="auto", help="APF pair finder"
    )
    p.add_argument("--no-report", action="store_true", help="skip report.png")
    p.add_argument("--rrd", action="store_true", help="also write run.rrd (rerun)")


def run_simulate(ns: argparse.Namespace) -> int:
    from zenform.results import write_results
    from zenform.simulate import simulate

    sc = load_scenario(ns.scenario, ns.overrides)
    with progress_bar() as bar:
        task = bar.add_task(f"simulate {sc.name}", total=sc.n_steps, info="")

        def tick(k: int, total: int) -> None:
            bar.update(task, completed=k, info=f"t={k * sc.dt:.1f} s")

        tr = simulate(sc, log_every=ns.log_every, pair_finder=ns.pairs, progress=tick)
    metrics = write_results(ns.out, tr, sc, report=not ns.no_report)
    if ns.rrd:
        from zenform.rerun_log import RerunLogger, new_recording_id

        log = RerunLogger(new_recording_id(), save_path=ns.out / "run.rrd")
        log.log_trajectory(tr, sc)
        log.close()
    console.print(metrics_table(metrics, f"{sc.name}: {sc.n_robots} robots, {sc.duration:g} s"))
    console.print(f"results in [bold]{ns.out}[/bold]")
    return 0


# --- report ---------------------------------------------------------------


def _report_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, help="a folder written by simulate or run")
    p.add_argument("--no-report", action="store_true", help="only metrics.json")


def run_report(ns: argparse.Namespace) -> int:
    from zenform.results import rebuild

    metrics = rebuild(ns.run_dir, report=not ns.no_report)
    console.print(metrics_table(metrics, str(ns.run_dir)))
    return 0


# --- entry point ----------------------------------------------------------


def _program(module: str, fn: str) -> Handler:
    """A handler living in one of the program packages (agent, worldsim, ...)."""

    def run(ns: argparse.Namespace) -> int:
        import importlib

        return int(getattr(importlib.import_module(module), fn)(ns))

    return run


def _program_args(module: str, fn: str) -> Callable[[argparse.ArgumentParser], None]:
    def add(p: argparse.ArgumentParser) -> None:
        import importlib

        getattr(importlib.import_module(module), fn)(p)

    return add


# name: (help, add_args, handler)
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Handler]] = {
    "simulate": (
        "run the scenario centrally (the reference simulator)",
        _simulate_args,
        run_simulate,
    ),
    "report": (
        "rebuild metrics.json and report.png from a result folder",
        _report_args,
        run_report,
    ),
}
# The programs: their code lives in the program packages, imported on use.
for _name, _module, _fn, _help in (
    (
        "run",
        "launch.main",
        "run",
        "run distributed: router, worldsim, leader, one process per agent",
    ),
    ("agents", "launch.main", "agents", "start agents here for a run whose router is elsewhere"),
    ("router", "launch.main", "router", "a standalone Zenoh router"),
    ("agent", "agent.main", "main", "one robot's agent process"),
    ("worldsim", "worldsim.main", "main", "the world: ground truth, clock, watchdog, recording"),
    ("leader", "leader.main", "main", "the virtual leader"),
    ("sweep", "launch.sweep", "main", "parameter sweep: a scenario over a grid of values × seeds"),
    ("secure", "launch.secure", "main", "create TLS certificates, credentials and ACL for a run"),
):
    _args_fn = {"run": "add_run_args", "agents": "add_agents_args", "router": "add_router_args"}
    COMMANDS[_name] = (
        _help,
        _program_args(_module, _args_fn.get(_name, "add_args")),
        _program(_module, _fn),
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="zenform", description="Formation control of unicycle robots over Eclipse Zenoh."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_, add_args, _) in COMMANDS.items():
        add_args(sub.add_parser(name, help=help_, description=help_))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    try:
        return COMMANDS[ns.command][2](ns)
    except ScenarioError as exc:
        console.print(f"[red]error:[/red] {exc}")
        return 2
    except KeyboardInterrupt:
        console.print("[yellow]interrupted[/yellow]")
        return 130


if __name__ == "__main__":
    sys.exit(main())
