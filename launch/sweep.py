"""`zenform sweep`: run a scenario over a grid of values × seeds, in child processes.

    zenform sweep SCENARIO.toml --vary network.delay=0,0.05,0.1 --vary control.c2=0.3,0.5 \
        --seeds 5 --out DIR [--runner simulate|run] [--run-mode lockstep|realtime] [--jobs N]

Every run is `python -m launch.cli <runner> SCENARIO --out DIR/runs/<run_id> --set ...`
in its own process group, with a per-run timeout. A run that fails (non-zero
exit, timeout, no metrics.json) becomes a "failed" row of DIR/results.csv with
the last lines of its output as the error; it never stops the sweep. Running
the same command again resumes: finished runs are skipped, failed and missing
ones are run (see `zenform.experiments.sweep` for the exact rule).

Exit codes: 0 every run ok; 3 the sweep completed but some runs failed (their
rows say why; summary.md lists them); 2 the sweep could not start (bad --vary
or --set, unreadable scenario, DIR holding a different sweep); 130 interrupted
(Ctrl-C / SIGTERM: running children are stopped by process group, rows
already written stay, the interrupted runs are pending for the next resume).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
import uuid
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from launch.proc import Child
from zenform.config.args import add_set_arg
from zenform.config.network import LINK_KIND
from zenform.console import console, error, progress_bar
from zenform.experiments import sweep as sw
from zenform.outputs.results import RUNNER_LOG

EXIT_SOME_FAILED = 3
LOG = RUNNER_LOG  # the child's stdout+stderr, inside its run folder (kept by --out checks)
_ERROR_LINES = 6
_GRACE = {"simulate": 3.0, "run": 45.0}  # s between SIGTERM and SIGKILL of a run
_ROOT = Path(__file__).resolve().parent.parent
_BOX = "│┃┆└┌┏┗┡┢━─╭╰╞├┝┠"


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    p.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="a scenario value to vary, e.g. network.delay=0,0.05,0.1 (repeatable; "
        "the runs are every combination)",
    )
    p.add_argument("--seeds", type=int, default=1, help="seeds per combination (default 1)")
    p.add_argument(
        "--base-seed",
        type=int,
        default=None,
        help="first seed; seed k is base+k (default: the scenario's scenario.seed)",
    )
    p.add_argument("--out", type=Path, default=Path("runs/sweep"), help="sweep folder")
    p.add_argument(
        "--runner",
        choices=["simulate", "run"],
        default="simulate",
        help="simulate (central, fast) or run (distributed, one process per robot)",
    )
    p.add_argument(
        "--run-mode",
        dest="run_mode",
        choices=["lockstep", "realtime"],
        default=None,
        help="for --runner run: lockstep (default) or realtime",
    )
    p.add_argument(
        "--transport",
        choices=["zenoh", "memory"],
        default="zenoh",
        help="for --runner run: zenoh (processes) or memory (the same nodes in one process)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="runs in parallel (default 2 for simulate, 1 for run: a run is many processes)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=600.0,
        help="wall seconds per run before it is killed and recorded as failed (default 600)",
    )
    add_set_arg(p, "override a scenario value in every run (repeatable; --vary wins)")
    p.add_argument("--reports", action="store_true", help="keep each run's report.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


# --- children ---------------------------------------------------------------------


@dataclass
class _Job:
    spec: sw.RunSpec
    run_dir: Path
    child: Child
    namespace: str | None
    started: float = field(default_factory=time.monotonic)
    killed_at: float | None = None  # monotonic time of the SIGTERM, if we stopped it
    reason: str = ""

    @property
    def proc(self) -> subprocess.Popen[bytes]:
        return self.child.proc

    def signal(self, sig: int) -> None:
        self.child.signal(sig)


def _argv(
    ns: argparse.Namespace, spec: sw.RunSpec, run_dir: Path, namespace: str | None
) -> list[str]:
    argv = [sys.executable, "-m", "launch.cli", ns.runner, str(ns.scenario)]
    argv += ["--out", str(run_dir)]
    for o in [*ns.overrides, *spec.overrides()]:
        argv += ["--set", o]
    if ns.runner == "run":
        argv += ["--quiet", "--no-rerun", "--run-mode", ns.run_mode or "lockstep"]
        argv += ["--transport", ns.transport]

        if namespace:
            argv += ["--namespace", namespace]
    if not ns.reports:
        argv.append("--no-report")
    return argv


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_ROOT), env.get("PYTHONPATH", "")) if p)
    env.setdefault("COLUMNS", "200")  # rich wraps error lines less
    return env


def _start(ns: argparse.Namespace, spec: sw.RunSpec, out: Path) -> _Job:
    run_dir = out / sw.RUNS / spec.run_id
    shutil.rmtree(run_dir, ignore_errors=True)  # a retry starts clean: no stale metrics
    run_dir.mkdir(parents=True)
    namespace = f"zenform/sweep-{uuid.uuid4().hex[:10]}" if ns.runner == "run" else None
    child = Child(spec.run_id, _argv(ns, spec, run_dir, namespace), run_dir / LOG, _env(), "wb")
    return _Job(spec, run_dir, child, namespace)


def _kill_orphans(job: _Job) -> None:
    """After a `run` launcher was SIGKILLed: its children (own groups, listed in pids.json)."""
    if not job.namespace:
        return
    try:
        pids = json.loads((job.run_dir / "pids.json").read_text()).values()
    except (OSError, ValueError, AttributeError):
        return
    for pid in pids:
        try:
            cmd = Path(f"/proc/{int(pid)}/cmdline").read_bytes()
        except (OSError, ValueError, TypeError):
            continue
        if job.namespace.encode() in cmd:  # surely ours, not a reused pid
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(int(pid), signal.SIGKILL)


def _tail(path: Path, n: int = _ERROR_LINES) -> str:
    try:
        text = path.read_bytes()[-20000:].decode("utf-8", "replace")
    except OSError:
        return ""
    lines = [
        ln.strip()
        for ln in text.replace("\r", "\n").splitlines()
        if ln.strip() and ln.strip()[0] not in _BOX  # rich tables and bars are no error text
    ]
    return " | ".join(lines[-n:])[-800:]


def _stop(job: _Job, reason: str) -> None:
    if job.killed_at is None:
        job.reason = reason
        job.killed_at = time.monotonic()
        job.signal(signal.SIGTERM)


def _reap(job: _Job) -> None:
    """SIGKILL whatever is left of the job and wait for it."""
    job.signal(signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        job.proc.wait(timeout=10)
    _kill_orphans(job)
    job.child.close_log()


def _finish(job: _Job) -> dict[str, Any]:
    """The row of a job whose process has ended."""
    wall = time.monotonic() - job.started
    rc = job.proc.returncode
    _reap(job)  # the group may hold stragglers
    log = job.run_dir / LOG
    if job.reason:  # a timeout: its output tells little, the log is there
        error = f"{job.reason} (output in {log})"
    elif rc != 0 or not sw.run_complete(job.run_dir):
        error = f"exit code {rc}" if rc != 0 else "no usable metrics.json"
        tail = _tail(log)
        error = f"{error}: {tail}" if tail else error
    else:
        error = ""
    return sw.row_from_run(job.spec, job.run_dir, error=error, wall_s=wall)


def _terminate_all(running: list[_Job], grace: float) -> None:
    """Stop every running job: SIGTERM its group, wait up to `grace` s, then SIGKILL."""
    for job in running:
        _stop(job, "interrupted")
    deadline = time.monotonic() + grace
    try:
        while any(j.proc.poll() is None for j in running) and time.monotonic() < deadline:
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass  # a second Ctrl-C: no more waiting
    for job in running:
        _reap(job)


# --- the sweep --------------------------------------------------------------------


def _config(ns: argparse.Namespace) -> dict[str, Any]:
    """The settings every run of a sweep folder must share (seeds and --vary may grow)."""
    return {
        "scenario": str(ns.scenario.resolve()),
        "runner": ns.runner,
        "mode": (ns.run_mode or "lockstep") if ns.runner == "run" else None,
        "sets": list(ns.overrides),
    }


def _check_config(out: Path, cfg: dict[str, Any]) -> None:
    """DIR/sweep.json: refuse to resume a sweep with different fixed settings into DIR."""
    path = out / "sweep.json"
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            old = {}
        diff = [k for k in cfg if k in old and old[k] != cfg[k]]
        if diff:
            k = diff[0]
            raise sw.SweepError(
                f"{out} holds a sweep with {k} = {old[k]!r}, this one has {cfg[k]!r}; "
                "expected the same scenario, runner, mode and --set (or a new --out)"
            )
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(cfg, indent=2) + "\n")


def _setup(ns: argparse.Namespace) -> tuple[list[sw.Vary], list[sw.RunSpec]]:
    from zenform.config.scenario import ScenarioError, apply_overrides

    if ns.runner == "simulate" and ns.run_mode is not None:
        raise sw.SweepError(
            "--run-mode: expected only with --runner run (simulate has no run mode)"
        )
    if ns.timeout <= 0:
        raise sw.SweepError(f"--timeout {ns.timeout:g}: expected a positive number of seconds")
    if ns.jobs is not None and ns.jobs < 1:
        raise sw.SweepError(f"--jobs {ns.jobs}: expected an integer >= 1")
    varies = [sw.parse_vary(v) for v in ns.vary]
    try:
        raw = tomllib.loads(ns.scenario.read_text(encoding="utf-8"))
        raw = apply_overrides(raw, ns.overrides)  # a bad --set fails here, not N times
    except FileNotFoundError:
        raise sw.SweepError(f"{ns.scenario}: no such scenario file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise sw.SweepError(f"{ns.scenario}: not valid TOML ({exc})") from None
    except ScenarioError as exc:
        raise sw.SweepError(str(exc)) from None
    base = ns.base_seed
    if base is None:
        seed = (
            raw.get("scenario", {}).get("seed", 0) if isinstance(raw.get("scenario"), dict) else 0
        )
        base = seed if isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0 else 0
    specs = sw.expand(varies, ns.seeds, base)
    for o in specs[0].overrides():  # the vary keys must fit the file's tables
        try:
            apply_overrides(raw, [o])
        except ScenarioError as exc:  # said of the flag the key came from
            raise sw.SweepError(str(exc).replace("--set ", "--vary ", 1)) from None
    # every combination parsed here, once (seeds change only scenario.seed): an
    # unknown key or a bad value is refused before any run starts or sweep.json
    # is written, rather than failing every run of the grid
    from zenform.config.scenario import load_scenario

    if ns.runner == "simulate":
        from zenform.law.simulate import unmodelled, unmodelled_key

        for key, _ in varies:  # its runs would differ only where the simulator looks
            why = unmodelled_key(key)
            if why is not None:
                raise sw.SweepError(
                    f"--vary {key}: {why}; expected --runner run, or a key it models"
                )
    notes: dict[str, None] = {}  # what the reference simulator leaves out, in order
    # the neighbour-pose delay it models, per grid point (by its params)
    delays: dict[tuple[tuple[str, Any], ...], float] = {}
    for spec in {spec.params: spec for spec in specs}.values():
        try:
            sc = load_scenario(ns.scenario, [*ns.overrides, *spec.overrides()])
        except ScenarioError as exc:
            try:  # the --set alone, or the varied values?
                load_scenario(ns.scenario, ns.overrides)
            except ScenarioError:
                raise sw.SweepError(str(exc)) from None
            where = ", ".join(f"{k}={sw.value_text(v)}" for k, v in spec.params)
            raise sw.SweepError(f"{exc} (in the runs with {where})") from None
        if ns.runner == "simulate":
            notes.update(dict.fromkeys(unmodelled(sc)))
            delays[spec.params] = sc.network.params(LINK_KIND, None, None).delay
    for key, values in varies if ns.runner == "simulate" else ():
        if key.startswith("network.") and len(values) > 1 and not _moves(key, delays):
            raise sw.SweepError(
                f"--vary {key}: no run's {LINK_KIND} delay changes with it (a more "
                f"specific key of the scenario or --set, e.g. network.kinds.{LINK_KIND}.delay, "
                "overrides it), and that delay is all of [network] the reference "
                "simulator models; expected --runner run, or the key that sets it"
            )
    for note in notes:  # said once here, not only in each run's log
        print(f"zenform sweep: simulate: {note}", file=sys.stderr)
    sw.check_header(ns.out / sw.RESULTS, sw.columns(varies))
    _check_config(ns.out, _config(ns))
    return varies, specs


def _moves(key: str, delays: Mapping[tuple[tuple[str, Any], ...], float]) -> bool:
    """Whether two grid points that differ in `key` alone have different
    modelled delays (`delays`: each grid point's, by its params)."""
    seen: dict[tuple[tuple[str, Any], ...], float] = {}
    for params, delay in delays.items():
        rest = tuple(p for p in params if p[0] != key)
        if seen.setdefault(rest, delay) != delay:
            return True
    return False


def main(ns: argparse.Namespace) -> int:

    try:
        varies, specs = _setup(ns)
    except sw.SweepError as exc:
        error(str(exc))
        return 2
    out: Path = ns.out
    cols = sw.columns(varies)
    todo = sw.pending(specs, out)
    jobs = ns.jobs or (1 if ns.runner == "run" else 2)
    done0 = len(specs) - len(todo)
    console.print(
        f"sweep: {len(specs)} runs ({len(specs) // ns.seeds} combinations × {ns.seeds} seeds), "
        f"{done0} already done, {len(todo)} to run with {jobs} job(s) [{ns.runner}]"
    )

    restore = _signals_as_interrupt()
    queue = deque(todo)
    running: list[_Job] = []
    failed = 0
    interrupted = False
    bar = None if ns.quiet else progress_bar()
    try:
        if bar is not None:
            bar.start()
            task = bar.add_task("sweep", total=len(specs), completed=done0, info="")
        while queue or running:
            while queue and len(running) < jobs:
                with _signals_held():  # a started child is always in `running`
                    running.append(_start(ns, queue.popleft(), out))
            time.sleep(0.05)
            now = time.monotonic()
            for job in list(running):
                if job.proc.poll() is None:
                    if job.killed_at is None and now - job.started > ns.timeout:
                        _stop(job, f"timeout: killed after {ns.timeout:g} s")
                    elif job.killed_at is not None and now - job.killed_at > _GRACE[ns.runner]:
                        job.signal(signal.SIGKILL)
                    continue
                running.remove(job)
                row = _finish(job)
                with _signals_held():  # a row is written whole or not at all
                    sw.append_row(out / sw.RESULTS, row, cols)
                if row["status"] != "ok":
                    failed += 1
                    console.print(f"[yellow]failed[/yellow] {job.spec.run_id}: {row['error']}")
            if bar is not None:
                bar.update(
                    task,
                    completed=len(specs) - len(queue) - len(running),
                    info=f"failed {failed}  running {len(running)}",
                )
    except KeyboardInterrupt:
        interrupted = True
        console.print("[yellow]interrupted: stopping the running runs[/yellow]")
        _terminate_all(running, _GRACE[ns.runner])
        running.clear()
    finally:
        if bar is not None:
            bar.stop()
        for job in running:  # only on an unexpected error: leave no child behind
            _terminate_all([job], 0.0)
        restore()
    if interrupted:
        console.print(
            f"rows so far in [bold]{out / sw.RESULTS}[/bold]; run the same command to resume"
        )
        return 130

    sw.compact(out / sw.RESULTS)
    rows = sw.rows_for(specs, out)
    (out / sw.SUMMARY).write_text(sw.summarise(rows, varies))
    sw.plot(rows, varies, out / sw.FIGURE)
    bad = [r for r in rows if r["status"] != "ok"]
    console.print(
        f"{len(rows) - len(bad)} ok, {len(bad)} failed of {len(specs)} runs\n"
        f"results in [bold]{out / sw.RESULTS}[/bold], summary [bold]{out / sw.SUMMARY}"
        f"[/bold], figure [bold]{out / sw.FIGURE}[/bold], runs in {out / sw.RUNS}"
    )
    ids = {s.run_id for s in specs}
    others = [rid for rid in sw.latest(sw.read_rows(out / sw.RESULTS)) if rid not in ids]
    if others:  # an earlier, larger grid's rows: kept (a sweep resumes), not summarised
        console.print(
            f"{out / sw.RESULTS} also holds {len(others)} run(s) of an earlier grid "
            f"(e.g. {others[0]}), left out of the summary and the figure"
        )
    if bad:
        console.print(
            f"[yellow]warning:[/yellow] {len(bad)} run(s) failed (exit {EXIT_SOME_FAILED}); "
            "run the same command again to retry them"
        )
        return EXIT_SOME_FAILED
    return 0


def _signals_as_interrupt() -> Any:
    """SIGINT and SIGTERM raise KeyboardInterrupt while the sweep runs (even where a
    shell started us with SIGINT ignored); returns a function restoring the old handlers."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for sig, h in old.items():
            signal.signal(sig, h)

    return restore


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back (delivered on exit) around a critical write."""
    sigs = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="zenform sweep",
        description="run a scenario over a grid of values × seeds",
        epilog="exit codes: 0 all ok, 3 some runs failed, 2 bad arguments, 130 interrupted",
    )
    add_args(p)
    return p


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
