"""`zenform simulate` and `zenform report`: the jobs that need no network."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from zenform.config.args import add_scenario_args, positive_int
from zenform.config.errors import ScenarioError, fmt
from zenform.config.scenario import load_scenario
from zenform.console import console, metrics_table, progress_bar, warn_all

if TYPE_CHECKING:
    from zenform.outputs.drawing import ReportWorkers


def add_simulate_args(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p)
    p.add_argument("--out", type=Path, default=Path("runs/simulate"), help="result folder")
    p.add_argument(
        "--force",
        action="store_true",
        help="clear a non-empty --out folder first (refused without it: stale results)",
    )
    p.add_argument(
        "--log-every",
        type=positive_int,
        default=1,
        help="record every k-th step (the metrics are then those of the samples kept)",
    )
    p.add_argument(
        "--pairs", choices=["auto", "dense", "verlet"], default="auto", help="APF pair finder"
    )
    p.add_argument("--no-report", action="store_true", help="skip report.png")
    p.add_argument("--rrd", action="store_true", help="also write run.rrd (rerun)")


def simulate(ns: argparse.Namespace) -> int:
    from zenform.outputs.drawing import ReportWorkers

    # forked first of all: the lead imports matplotlib on the other core while
    # this process reads the scenario, then builds the report's frame while the
    # loop runs (zenform/outputs/drawing.py)
    workers = None if ns.no_report else ReportWorkers.start()
    try:
        return _simulate(ns, workers)
    finally:
        if workers is not None:
            workers.close()  # a refused scenario, a failed or interrupted run: no worker left


def _simulate(ns: argparse.Namespace, workers: ReportWorkers | None) -> int:
    import numpy as np

    from zenform.law.simulate import reference_sensing, samples
    from zenform.law.simulate import simulate as run
    from zenform.outputs.provenance import write_provenance
    from zenform.outputs.results import Background, prepare_out, write_results

    sc = load_scenario(ns.scenario, ns.overrides)
    # before the run: its results only, never an earlier run's
    prepare_out(ns.out, ns.force, scenario=ns.scenario)
    if workers is not None:
        # the loop writes its samples where they read them (ReportWorkers.shared)
        workers.begin(sc, samples=samples(sc, ns.log_every))
    warn_all(sc.warnings)
    # beside the loop (after the fork: the workers start no thread's copy): its
    # git calls take 10-30 ms (zenform/outputs/provenance.py)
    command = ["zenform", *getattr(ns, "argv", sys.argv[1:])]
    provenance = Background("write-provenance", write_provenance, ns.out, command)
    try:
        with progress_bar() as bar:
            task = bar.add_task(f"simulate {sc.name}", total=sc.n_steps, info="")

            def tick(k: int, total: int) -> None:
                bar.update(task, completed=k, info=f"t={k * sc.dt:.1f} s")

            sensing, unmodelled = reference_sensing(sc)
            warn_all([f"simulate: {note}" for note in unmodelled])
            tr = run(
                sc,
                log_every=ns.log_every,
                pair_finder=ns.pairs,
                progress=tick,
                sensing=sensing,
                out=None if workers is None else workers.shared,
            )
        series = None
        if sensing is not None:  # the poses the robots sent, for the pose rates
            series = [
                (np.asarray(s, dtype=float) * sc.dt, np.arange(1, len(s) + 1))
                for s in sensing.sent_steps
            ]
        metrics = write_results(
            ns.out,
            tr,
            sc,
            report=not ns.no_report,
            pose_series=series,
            warn=lambda w: warn_all([w]),
            workers=workers,
            log_every=ns.log_every,
        )
    finally:
        if workers is not None:
            workers.close()  # a failed or interrupted run leaves no worker behind
        failed = provenance.join(reraise=False)
        if failed is not None:  # the results stand without it; say so
            warn_all([f"{ns.out / 'provenance.json'}: not written ({failed})"])
    if ns.rrd:
        from zenform.outputs.rerun_log import RerunLogger, new_recording_id

        log = RerunLogger(new_recording_id(), save_path=ns.out / "run.rrd")
        log.log_trajectory(tr, sc)
        log.close()
    robots = "1 robot" if sc.n_robots == 1 else f"{sc.n_robots} robots"
    console.print(metrics_table(metrics, f"{sc.name}: {robots}, {sc.duration:g} s"))
    console.print(f"results in [bold]{ns.out}[/bold]")
    return 0


def add_report_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, help="a folder written by simulate or run")
    p.add_argument("--no-report", action="store_true", help="only metrics.json")


def report(ns: argparse.Namespace) -> int:
    from zenform.outputs.results import rebuild

    if not ns.run_dir.is_dir():
        raise ScenarioError(
            f"run_dir {fmt(str(ns.run_dir))}: no such folder; expected a folder written by "
            "zenform simulate or zenform run"
        )
    if not (ns.run_dir / "scenario.toml").is_file():
        raise ScenarioError(
            f"run_dir {fmt(str(ns.run_dir))}: no scenario.toml; expected a folder written by "
            "zenform simulate or zenform run"
        )
    from zenform.outputs.recording import UNREADABLE, NoRecordError

    npz = ns.run_dir / "trajectory.npz"
    if npz.exists():  # read here first, so that a damaged file is named as such
        from zenform.law.simulate import Trajectory

        try:
            Trajectory.load(npz)
        except UNREADABLE as exc:
            again = (
                " (delete it to rebuild from record/)" if (ns.run_dir / "record").is_dir() else ""
            )
            raise ScenarioError(
                f"{fmt(str(npz))}: unreadable ({exc}); expected the arrays zenform writes{again}"
            ) from None
    try:
        metrics = rebuild(ns.run_dir, report=not ns.no_report, warn=lambda w: warn_all([w]))
    except NoRecordError:  # neither trajectory.npz nor a readable record/ chunk
        raise ScenarioError(
            f"run_dir {fmt(str(ns.run_dir))}: no trajectory.npz and no readable chunk in "
            "record/ (a run stopped before it recorded anything?); expected a folder "
            "holding a run's samples"
        ) from None
    name = load_scenario(ns.run_dir / "scenario.toml").name  # read already: rebuild needed it
    console.print(metrics_table(metrics, f"{name}: {ns.run_dir}"))
    return 0
