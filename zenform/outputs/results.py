"""A run's result folder: trajectory.npz, metrics.json, scenario.toml, report.png.

`zenform simulate`, `zenform run` and `zenform report` all write the same
layout through these functions, so a centralized and a distributed run of one
scenario can be compared file by file.
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import math
import shutil
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from zenform.config.errors import ScenarioError, fmt
from zenform.config.scenario import Scenario, load_scenario, write_scenario
from zenform.law.simulate import Trajectory
from zenform.outputs.metrics import PoseSeries, compute_metrics, pose_rates

if TYPE_CHECKING:
    from zenform.outputs.drawing import ReportWorkers
    from zenform.outputs.recording import RecordGap

# The log a supervisor (launch/sweep.py) keeps inside the folder it hands a run:
# the run neither counts it as an earlier result nor clears it.
RUNNER_LOG = "runner.log"
# What zenform writes into a result folder (simulate, run and its nodes, report);
# `--force` clears these and nothing else: an --out that holds anything more is
# not a result folder, and a slip of the flag must not delete a user's files.
RESULT_FILES = frozenset(
    {
        "trajectory.npz",
        "metrics.json",
        "scenario.toml",
        "report.png",
        "provenance.json",
        "latency.json",
        "events.jsonl",
        "run.rrd",
        "run.mcap",
        "pids.json",
        ".write-test",
        RUNNER_LOG,
    }
)
# each folder a run writes, and what it writes in it
RESULT_DIRS = {
    "record": ("chunk-*.npz", ".chunk-*.tmp.npz"),
    "logs": ("*.log",),
    "rrd-parts": ("*.rrd",),
}


def _foreign(p: Path) -> str | None:
    """The first thing at `p` (an entry of a result folder) that no zenform run
    writes, as a path under the folder; None where it is all a run's. (A file's
    temporary twin, left by a killed writer, is a run's: `.report.png.tmp`.)"""
    if p.is_dir() and not p.is_symlink():
        kinds = RESULT_DIRS.get(p.name)
        if kinds is None:
            return p.name
        for q in sorted(p.iterdir()):
            if not (q.is_file() and any(fnmatch.fnmatch(q.name, k) for k in kinds)):
                return f"{p.name}/{q.name}"
        return None
    name = p.name
    ours = name in RESULT_FILES or (
        name.endswith(".tmp") and any(f in name for f in RESULT_FILES if f != RUNNER_LOG)
    )
    return None if ours else name


def prepare_out(out: Path, force: bool, flag: str = "--out", scenario: Path | None = None) -> None:
    """Make `out` an empty, writable result folder, or raise a ScenarioError naming `flag`.

    A folder holding an earlier run's files is refused unless `force`, which
    clears it first: results left from another run must never pass for this one's.
    `scenario`, the file being run, is never cleared: a folder holding it is refused.
    """
    where = f"{flag} {fmt(str(out))}"
    if scenario is not None and out.resolve() in scenario.resolve().parents:
        raise ScenarioError(
            f"{where}: holds the scenario being run ({fmt(str(scenario))}); expected "
            "another folder for the results"
        )
    if out.exists() and not out.is_dir():
        raise ScenarioError(f"{where}: is a file; expected a folder for the results")
    old = [p for p in out.iterdir() if p.name != RUNNER_LOG] if out.is_dir() else []
    if old and not force:
        raise ScenarioError(
            f"{where}: folder is not empty (holds {old[0].name}, from an earlier run?); "
            "expected a new or empty folder, or --force to clear it"
        )
    if old:
        here = Path.cwd().resolve()
        target = out.resolve()
        if target in (Path.home().resolve(), *here.parents, here):
            raise ScenarioError(f"{where}: refusing to clear this folder; expected a result folder")
        foreign = sorted(f for p in old if (f := _foreign(p)) is not None)
        if foreign:
            more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
            raise ScenarioError(
                f"{where}: holds {fmt(foreign[0])}{more}, which no zenform run writes; "
                "--force clears only an earlier run's results: expected a result folder"
            )
        for p in old:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.touch()
        probe.unlink()
    except OSError as exc:
        raise ScenarioError(
            f"{where}: cannot write there ({exc.strerror or exc}); expected a writable folder"
        ) from None


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None  # JSON has no inf/NaN; null means "not defined"
    if isinstance(v, Mapping):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    return v


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_jsonable(data), indent=2, sort_keys=True) + "\n")
    tmp.replace(path)  # atomic: a reader never sees half a file


def write_results(
    out: str | Path,
    tr: Trajectory,
    sc: Scenario,
    *,
    extra_metrics: Mapping[str, Any] | None = None,
    report: bool = True,
    save_trajectory: bool = True,
    warn: Callable[[str], None] = print,
    pose_series: PoseSeries | None = None,
    workers: ReportWorkers | None = None,
    log_every: int | None = None,
) -> dict[str, Any]:
    """Write the result folder; returns the metrics written. A latency.json
    already there (a distributed run) adds its panels to report.png.
    `pose_series` (per robot: times, poses sent by then) adds the pose rates
    before and after the formation settled (metrics.pose_rates). `workers`
    (started before the run) draw report.png in bands beside the metrics;
    they are closed on return either way.

    trajectory.npz is written on a second thread meanwhile: its deflating and
    CRCs run without the GIL, beside the metrics and the report (with workers,
    once the metrics are done: it would slow them, and the workers wait for them).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if workers is not None:
        if report:
            workers.take(tr)  # they draw its panels while the metrics are computed
        else:
            workers.close()
            workers = None
    write_scenario(sc, out / "scenario.toml")
    saving: Background | None = None

    def save() -> None:  # on a second thread: its deflating and CRCs run without the GIL
        nonlocal saving
        if save_trajectory:
            saving = Background("write-trajectory", tr.save, out / "trajectory.npz")

    if workers is None:
        save()  # beside the metrics and the report
    try:
        metrics = compute_metrics(tr, sc, log_every)  # the samples' step, where known
        if extra_metrics:
            metrics.update(extra_metrics)
        if pose_series is not None:
            rates = pose_rates(pose_series, metrics["settle_time_s"], metrics["duration_s"])
            metrics.update(rates)
        write_json(out / "metrics.json", metrics)
        try:
            if report and workers is not None:
                workers.finish(metrics, read_latency(out, warn))
                save()  # while the workers draw: the metrics had the GIL to themselves
                workers.draw(out / "report.png", warn)
            elif report:
                from zenform.outputs.report import write_report  # matplotlib only when drawing

                write_report(tr, sc, out / "report.png", metrics, read_latency(out, warn))
        except Exception as exc:  # a figure is never worth the rest of the folder
            if workers is not None:
                workers.close()
            if saving is None:  # the workers' path saves once the metrics are done
                save()
            warn(
                f"report.png not drawn ({type(exc).__name__}: {exc}); "
                f"zenform report {out} draws it from the folder"
            )
    except BaseException:
        if workers is not None:
            workers.close()
        if saving is None and save_trajectory:  # the metrics failed before it started
            with contextlib.suppress(Exception):
                tr.save(out / "trajectory.npz")  # the recorded data is never lost
        if saving is not None:
            saving.join(reraise=False)  # this error is the one to tell
        raise
    if saving is not None:
        saving.join()  # the folder is complete (or the save's error raised) on return
    return metrics


class Background:
    """fn(*args) on a thread started now; join() waits and re-raises its exception."""

    def __init__(self, name: str, fn: Callable[..., object], *args: object) -> None:
        self._error: BaseException | None = None

        def run() -> None:
            try:
                fn(*args)
            except BaseException as exc:  # handed to join()
                self._error = exc

        self._thread = threading.Thread(target=run, name=name, daemon=True)
        self._thread.start()

    def join(self, reraise: bool = True) -> BaseException | None:
        """Wait for fn; its exception is raised, or returned with reraise=False."""
        self._thread.join()
        if reraise and self._error is not None:
            raise self._error
        return self._error


def read_latency(out: Path, warn: Callable[[str], None] = print) -> dict[str, Any] | None:
    """A folder's latency.json, or None (none there; a broken one is said and skipped)."""
    path = out / "latency.json"
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        warn(f"{path}: unreadable ({exc}); report.png without latency panels")
        return None
    if not isinstance(data, dict):
        warn(f"{path}: expected a JSON object; report.png without latency panels")
        return None
    return data


def rebuild(
    out: str | Path, *, report: bool = True, warn: Callable[[str], None] = print
) -> dict[str, Any]:
    """Recompute metrics.json (and report.png) from a folder's recorded data.

    Stitched from record/ (no trajectory.npz), each unreadable chunk is told to
    `warn` (names, samples missing, sim times) and metrics.json gets
    record_gaps [[t0, t1], ...] (s, first and last missing sample),
    record_missing_samples and record_damaged_chunks.
    """
    out = Path(out)
    sc = load_scenario(out / "scenario.toml")
    gaps: list[RecordGap] | None = None
    if (out / "trajectory.npz").exists():
        tr = Trajectory.load(out / "trajectory.npz")
    else:  # worldsim died before writing it: stitch what it recorded
        from zenform.outputs.recording import read_record

        tr, gaps = read_record(out)
        for g in gaps:
            warn(g.describe())
        tr.save(out / "trajectory.npz")

    old: dict[str, Any] = {}
    if (out / "metrics.json").exists():
        try:
            old = json.loads((out / "metrics.json").read_text())
        except json.JSONDecodeError:
            old = {}
    metrics = compute_metrics(tr, sc)
    # keep figures only the runtime could measure (latency, drops, ...)
    if gaps is not None:  # this record's gaps, never an earlier rebuild's
        metrics["record_gaps"] = [[g.t0, g.t1] for g in gaps]
        metrics["record_missing_samples"] = sum(g.samples or 0 for g in gaps)
        metrics["record_damaged_chunks"] = [c for g in gaps for c in g.chunks]
    for k, v in old.items():
        metrics.setdefault(k, v)
    write_json(out / "metrics.json", metrics)
    if report:
        from zenform.outputs.report import write_report

        write_report(tr, sc, out / "report.png", metrics, read_latency(out, warn))
    return metrics


def dropped_summary(lat: Mapping[str, Any]) -> str | None:
    """'dropped messages: N (reason: count, ...)' from a run's latency.json
    figures, None if N = 0: worldsim's drops by reason, then each agent's as
    'agent i: count (reason count, ...)' (its summary's drop_<reason> counts;
    its total alone where the summary had none, as an outside agent's may)."""
    ws = lat.get("worldsim_dropped") or {}
    parts = [f"{r}: {int(c)}" for r, c in sorted(ws.items()) if c]
    total = sum(int(c) for c in ws.values())
    agents = lat.get("agents") or {}
    for i, a in sorted(agents.items(), key=lambda kv: int(kv[0])):
        n = int((a or {}).get("dropped_messages") or 0)
        if n <= 0:
            continue
        why = sorted((r, int(c)) for r, c in ((a or {}).get("drops") or {}).items() if c)
        named = f" ({', '.join(f'{r} {c}' for r, c in why)})" if why else ""
        parts.append(f"agent {i}: {n}{named}")
        total += n
    if total <= 0:
        return None
    return f"dropped messages: {total} ({', '.join(parts)})"
