"""Parameter sweeps: which runs, where their results go, and what they add up to.

A sweep is the cartesian product of a few varied scenario values (`--vary
key=v1,v2,...`) times a number of seeds. Each run is a `RunSpec` with a stable
`run_id`, which names its result folder `OUT/runs/<run_id>` and its row in
`OUT/results.csv`. This module is pure logic (no processes): expanding the
sweep, reading a finished run's folder into a row, the append-only CSV and the
resume rule, the markdown summary and the figure. `launch/sweep.py` runs it.

Resume rule (`pending`): a run is done when its *latest* row in results.csv has
status "ok" **and** its folder still holds a valid metrics.json. Everything
else is run again: runs never started, runs interrupted (they have no row),
runs whose folder was removed, and failed runs (a failure may be transient -
a timeout on a loaded machine, a killed process - so resuming retries it; a
failure that is deterministic simply fails again and is recorded again).

results.csv is append-only while a sweep runs (one flushed row per finished
run, so an interrupted sweep loses nothing it finished); a retried run adds a
new row and the latest row per run_id counts. `compact` rewrites the file
atomically to one row per run_id when a sweep completes.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
import re
import statistics
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomli_w

from zenform.config.errors import ScenarioError
from zenform.config.scenario import parse_value

Vary = tuple[str, list[Any]]

RESULTS = "results.csv"
SUMMARY = "summary.md"
FIGURE = "sweep.png"
RUNS = "runs"

# The metric columns of results.csv, after run_id, the varied parameters, seed,
# status and error: first those named as in metrics.json, then latency.json's
# and the run's wall time.
_FROM_METRICS = (
    "collisions",
    "min_robot_distance",
    "min_obstacle_distance",
    "settle_time_s",
    "rms_error_after_settle",
    "freeze_share",
    "max_abs_v",
    # poses sent per robot per second (docs/reckoning.md); a simulate run counts
    # them only when it models the hearing ([agent] options or a pose delay)
    "pose_rate_hz_before_settle",
    "pose_rate_hz_after_settle",
)
METRICS: tuple[str, ...] = (
    *_FROM_METRICS,
    "pose_age_p50_ms",
    "pose_age_p99_ms",
    "sense_act_p99_ms",
    "wall_s",
)
_INT_COLUMNS = {"seed", "collisions"}


class SweepError(ValueError):
    """A sweep that cannot be set up; the message quotes the bad input."""


# --- values and --vary ------------------------------------------------------------

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def toml_text(value: Any) -> str:
    """A scalar as TOML text (`0.05`, `true`, `"abc"`); `parse_toml_scalar` reads it back."""
    return tomli_w.dumps({"v": value}).split("=", 1)[1].strip()


def value_text(value: Any) -> str:
    """A scalar as a person writes it after --vary: a string that reads back as
    itself bare (`none`, `dead_reckoning`) without its TOML quotes, else TOML text;
    `parse_toml_scalar` reads either back exactly."""
    if isinstance(value, str):
        try:
            if parse_toml_scalar(value) == value:
                return value
        except ValueError:
            pass
    return toml_text(value)


def parse_toml_scalar(text: str) -> Any:
    """A --vary value: read as --set reads it (config.scenario.parse_value), a scalar."""
    try:
        value = parse_value(text)
    except ScenarioError:
        raise ValueError(text) from None
    if isinstance(value, list | dict):
        raise ValueError(text)
    return value


def _split_values(text: str) -> list[str]:
    """Split on commas outside quotes: `1,"a,b",c` → ['1', '"a,b"', 'c']."""
    out, cur, quote = [], [], ""
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
            cur.append(ch)
        elif ch == ",":
            out.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    out.append("".join(cur).strip())
    return out


def parse_vary(text: str) -> Vary:
    """`"network.delay=0,0.05,0.1"` → ("network.delay", [0, 0.05, 0.1]).

    Values are TOML scalars (numbers, true/false, quoted strings; a bare word
    is a string). Raises SweepError quoting the text and what was expected.
    """
    where = f'--vary "{text}"'
    example = "e.g. network.delay=0,0.05,0.1"
    if "=" not in text:
        raise SweepError(f"{where}: expected KEY=V1,V2,... ({example})")
    key, _, rest = text.partition("=")
    key = key.strip()
    parts = key.split(".")
    if len(parts) < 2 or not all(_BARE_KEY.match(p) for p in parts):
        raise SweepError(f"{where}: expected a dotted KEY like control.c2 before '=' ({example})")
    if key == "scenario.seed":
        raise SweepError(f"{where}: the seeds are set by --seeds and --base-seed, not --vary")
    if not rest.strip():
        raise SweepError(f"{where}: expected at least one value after '=' ({example})")
    values: list[Any] = []
    for item in _split_values(rest):
        if not item:
            raise SweepError(f"{where}: empty value; expected KEY=V1,V2,... ({example})")
        try:
            v = parse_toml_scalar(item)
        except ValueError:
            raise SweepError(
                f"{where}: {item!r} is not a value; expected numbers, true/false "
                "or strings (TOML scalars)"
            ) from None
        if any(_same(v, w) for w in values):
            raise SweepError(f"{where}: {item} appears twice; expected distinct values")
        values.append(v)
    return key, values


def _same(a: Any, b: Any) -> bool:
    return (
        isinstance(a, bool) == isinstance(b, bool)
        and isinstance(a, str) == isinstance(b, str)
        and a == b
    )


# --- the runs ---------------------------------------------------------------------

_UNSAFE = re.compile(r"[^A-Za-z0-9._=+-]")
_MAX_READABLE = 120


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: the varied values (in --vary order) and the seed."""

    params: tuple[tuple[str, Any], ...]
    seed: int

    def canonical(self) -> str:
        """An exact, unambiguous text of the spec (what run_id hashes)."""
        body = ";".join(f"{k}={toml_text(v)}" for k, v in self.params)
        return f"{body};scenario.seed={self.seed}"

    @property
    def run_id(self) -> str:
        """A folder-safe, stable id, e.g. `network.delay=0.05__seed=3`.

        Readable when the values are plain numbers or booleans; a short hash of
        the exact spec is appended when something had to be sanitised (strings,
        odd characters, very long ids), so ids never collide.
        """
        parts = [f"{k}={v if isinstance(v, str) else toml_text(v)}" for k, v in self.params]
        readable = "__".join([*parts, f"seed={self.seed}"])
        safe = _UNSAFE.sub("_", readable)
        exact = safe == readable and not any(isinstance(v, str) for _, v in self.params)
        if exact and len(safe) <= _MAX_READABLE:
            return safe
        digest = hashlib.sha1(self.canonical().encode()).hexdigest()[:8]
        return f"{safe[:_MAX_READABLE]}__{digest}"

    def overrides(self) -> list[str]:
        """The `--set` strings of this run, the seed last."""
        return [*(f"{k}={toml_text(v)}" for k, v in self.params), f"scenario.seed={self.seed}"]


def expand(varies: Sequence[Vary], seeds: int, base_seed: int) -> list[RunSpec]:
    """Every combination of the varied values × `seeds` seeds (base_seed + k).

    Order: the first varied key changes slowest, the seed fastest.
    """
    if seeds < 1:
        raise SweepError(f"--seeds {seeds}: expected an integer >= 1")
    if base_seed < 0:
        raise SweepError(f"--base-seed {base_seed}: expected an integer >= 0")
    keys = [k for k, _ in varies]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise SweepError(f"--vary {dup[0]} given twice; expected each key once")
    for k, vals in varies:
        if not vals:
            raise SweepError(f'--vary "{k}=": expected at least one value')
    specs = [
        RunSpec(params=tuple(zip(keys, combo, strict=True)), seed=base_seed + s)
        for combo in itertools.product(*(vals for _, vals in varies))
        for s in range(seeds)
    ]
    ids = [s.run_id for s in specs]
    if len(set(ids)) != len(ids):  # pragma: no cover - guarded by the hash suffix
        raise SweepError("two runs of the sweep got the same run_id")
    return specs


# --- one run's folder → one row ----------------------------------------------------


def columns(varies: Sequence[Vary]) -> list[str]:
    """The header of results.csv for a sweep varying these keys."""
    return ["run_id", *(k for k, _ in varies), "seed", "status", "error", *METRICS]


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def run_complete(run_dir: Path) -> bool:
    """A run folder with a usable metrics.json (not an "ended before its first step" one)."""
    m = _read_json(Path(run_dir) / "metrics.json")
    return m is not None and "error" not in m and "collisions" in m


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return None
    return float(v)


def _median(values: Iterable[Any]) -> float | None:
    vals = [x for x in (_num(v) for v in values) if x is not None]
    return float(statistics.median(vals)) if vals else None


def row_from_run(
    spec: RunSpec, run_dir: str | Path, *, error: str = "", wall_s: float | None = None
) -> dict[str, Any]:
    """The results.csv row of a finished run, read from its folder.

    `error` is what the runner saw going wrong (non-zero exit, timeout); a run
    without a usable metrics.json fails too. Metrics found are kept even for a
    failed run. pose_age_* are medians over the agents of their p50 / p99
    (latency.json, distributed runs only; None for simulate), in simulation
    time for lockstep runs and wall time for realtime runs.

    """
    run_dir = Path(run_dir)
    row: dict[str, Any] = {"run_id": spec.run_id, **dict(spec.params), "seed": spec.seed}
    row.update(dict.fromkeys(METRICS))
    m = _read_json(run_dir / "metrics.json")
    if m is None:
        error = error or f"no metrics.json in {run_dir}"
    elif "error" in m:
        error = error or f"metrics.json: {m['error']}"
    elif "collisions" not in m:
        error = error or "metrics.json has no collisions entry"
    if m is not None:
        for k in _FROM_METRICS:
            row[k] = _num(m.get(k))
        if row["collisions"] is not None:
            row["collisions"] = int(row["collisions"])
        row["sense_act_p99_ms"] = _num(m.get("sense_act_ms_p99"))
    lat = _read_json(run_dir / "latency.json")
    if lat is not None:
        agents = lat.get("agents") or {}
        # lockstep ages are counted in simulation time (the wall clock of a
        # lockstep or in-memory run says nothing about the network); realtime in wall time
        which = "pose_age_sim_ms" if lat.get("mode") == "lockstep" else "pose_age_ms"
        ages = [a.get(which) or {} for a in agents.values() if isinstance(a, dict)]

        row["pose_age_p50_ms"] = _median(a.get("p50") for a in ages)
        row["pose_age_p99_ms"] = _median(a.get("p99") for a in ages)
        sa = lat.get("sense_act_ms")
        if isinstance(sa, dict) and _num(sa.get("p99")) is not None:
            row["sense_act_p99_ms"] = _num(sa.get("p99"))
    row["wall_s"] = None if wall_s is None else round(float(wall_s), 3)
    row["status"] = "failed" if error else "ok"
    row["error"] = error
    return row


# --- results.csv -------------------------------------------------------------------


def _cell(key: str, value: Any) -> str:
    if value is None:
        return ""
    if key in {"run_id", "status", "error"}:
        return " ".join(str(value).split())  # one physical line per row
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, bool | str) or "." in key:
        return value_text(value)  # a varied parameter: read back exactly
    return str(value)


def _value(key: str, text: str) -> Any:
    if key in {"run_id", "status", "error"}:
        return text
    if text == "":
        return None
    if "." in key:  # a varied parameter (always a dotted key)
        try:
            return parse_toml_scalar(text)
        except ValueError:
            return text
    try:
        return int(text) if key in _INT_COLUMNS else float(text)
    except ValueError:
        return None


def read_header(path: str | Path) -> list[str] | None:
    """The header of an existing results.csv, None if there is none yet."""
    try:
        with open(path, newline="") as f:
            return next(csv.reader(f), None)
    except FileNotFoundError:
        return None


def check_header(path: str | Path, cols: Sequence[str]) -> None:
    """Refuse to append to a results.csv written for a different set of varied keys."""
    head = read_header(path)
    if head and list(head) != list(cols):
        raise SweepError(
            f"{path} has columns {head[1 : len(head) - len(METRICS) - 3]} as varied keys but "
            f"this sweep varies {list(cols[1 : len(cols) - len(METRICS) - 3])}; "
            "expected the same --vary keys (or a new --out)"
        )


def append_row(path: str | Path, row: Mapping[str, Any], cols: Sequence[str]) -> None:
    """Append one row (writing the header first if the file is new), flushed to disk."""
    path = Path(path)
    new = not path.exists() or path.stat().st_size == 0
    if not new:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"  # a row cut short by a crash: end it first
    with open(path, "a", newline="") as f:
        if not new and torn:
            f.write("\r\n")
        w = csv.writer(f)
        if new:
            w.writerow(cols)
        w.writerow([_cell(k, row.get(k)) for k in cols])
        f.flush()
        os.fsync(f.fileno())


def read_rows(path: str | Path) -> list[dict[str, Any]]:
    """Every row of results.csv, typed (numbers as numbers, empty as None), in file order.

    Rows cut short (a crash mid-write) or without a run_id are skipped.
    """
    try:
        f = open(path, newline="")  # noqa: SIM115 - closed below
    except FileNotFoundError:
        return []
    with f:
        reader = csv.reader(f)
        head = next(reader, None)
        if not head:
            return []
        return [
            {k: _value(k, t) for k, t in zip(head, rec, strict=True)}
            for rec in reader
            if len(rec) == len(head) and rec[0]
        ]


def latest(rows: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """The latest row of each run_id, in order of first appearance."""
    out: dict[str, dict[str, Any]] = {}
    for r in rows:
        out[str(r["run_id"])] = dict(r)
    return out


def pending(specs: Sequence[RunSpec], out: str | Path) -> list[RunSpec]:
    """The specs still to run: no "ok" latest row in results.csv, or no complete folder.

    Failed runs are pending again (retried on resume); see the module docstring.
    """
    out = Path(out)
    done = {rid for rid, r in latest(read_rows(out / RESULTS)).items() if r["status"] == "ok"}
    return [s for s in specs if s.run_id not in done or not run_complete(out / RUNS / s.run_id)]


def compact(path: str | Path) -> None:
    """Rewrite results.csv atomically with the latest row per run_id only."""
    path = Path(path)
    head = read_header(path)
    if not head:
        return
    rows = latest(read_rows(path)).values()
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        for r in rows:
            w.writerow([_cell(k, r.get(k)) for k in head])
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def rows_for(specs: Sequence[RunSpec], out: str | Path) -> list[dict[str, Any]]:
    """The latest row of each spec that has one, in spec order."""
    by_id = latest(read_rows(Path(out) / RESULTS))
    return [by_id[s.run_id] for s in specs if s.run_id in by_id]


# --- summary -----------------------------------------------------------------------

_SUMMARY_METRICS = tuple(m for m in METRICS if m != "collisions")


def _combos(rows: Sequence[Mapping[str, Any]], varies: Sequence[Vary]) -> list[tuple[Any, ...]]:
    """Parameter combinations: the sweep's product order, then any others found in rows."""
    keys = [k for k, _ in varies]
    order = list(itertools.product(*(vals for _, vals in varies)))
    for r in rows:
        c = tuple(r.get(k) for k in keys)
        if not any(_same_combo(c, o) for o in order):
            order.append(c)
    return order


def _same_combo(a: Sequence[Any], b: Sequence[Any]) -> bool:
    return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))


def _group(
    rows: Sequence[Mapping[str, Any]], varies: Sequence[Vary], combo: Sequence[Any]
) -> list[Mapping[str, Any]]:
    keys = [k for k, _ in varies]
    return [r for r in rows if _same_combo([r.get(k) for k in keys], combo)]


def stats(values: Iterable[Any]) -> dict[str, float] | None:
    """median, min, max, q1, q3 and n of the finite numbers among `values`; None if none."""
    vals = sorted(x for x in (_num(v) for v in values) if x is not None)
    if not vals:
        return None
    q = statistics.quantiles(vals, n=4, method="inclusive") if len(vals) > 1 else vals * 3
    return {
        "median": float(statistics.median(vals)),
        "min": vals[0],
        "max": vals[-1],
        "q1": float(q[0]),
        "q3": float(q[2]),
        "n": float(len(vals)),
    }


def _g(v: float | None) -> str:
    return "–" if v is None else f"{v:.4g}"


def _md(text: Any) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _label(varies: Sequence[Vary], combo: Sequence[Any]) -> str:
    if not varies:
        return "(base scenario)"
    return ", ".join(
        f"{k} = {value_text(v) if v is not None else '?'}"
        for (k, _), v in zip(varies, combo, strict=True)
    )


def summarise(rows: Sequence[Mapping[str, Any]], varies: Sequence[Vary]) -> str:
    """A markdown summary: an overview, one table per parameter combination, the failures.

    Statistics are over the *ok* runs (one per seed) of a combination: median
    and spread as min–max and IQR; collisions are also summed.
    """
    lines = ["# Sweep summary", ""]
    ok_all = sum(r["status"] == "ok" for r in rows)
    lines += [f"{len(rows)} runs: {ok_all} ok, {len(rows) - ok_all} failed.", ""]
    combos = [c for c in _combos(rows, varies) if _group(rows, varies, c)]
    keys = [k for k, _ in varies]
    lines += ["## Overview (medians over seeds)", ""]
    head = [*keys, "ok", "failed", "collisions (sum)", "min robot dist", "settle s", "rms err"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in combos:
        g = _group(rows, varies, c)
        ok = [r for r in g if r["status"] == "ok"]
        coll = sum(int(r["collisions"] or 0) for r in ok)
        cells = [value_text(v) if v is not None else "?" for v in c]
        for m in ("min_robot_distance", "settle_time_s", "rms_error_after_settle"):
            s = stats(r.get(m) for r in ok)
            cells.append(_g(s["median"] if s else None))
        # a run that did not settle has no settle time: the median is of those that did
        unsettled = sum(r.get("settle_time_s") is None for r in ok)
        if unsettled:
            cells[-2] += f" ({unsettled} not settled)"
        lines.append(
            "| "
            + " | ".join(
                [
                    *cells[: len(keys)],
                    str(len(ok)),
                    str(len(g) - len(ok)),
                    str(coll),
                    *cells[len(keys) :],
                ]
            )
            + " |"
        )
    lines.append("")
    for c in combos:
        g = _group(rows, varies, c)
        ok = [r for r in g if r["status"] == "ok"]
        seeds = sorted(int(r["seed"]) for r in g if r.get("seed") is not None)
        lines += [f"## {_label(varies, c)}", ""]
        coll = stats(r.get("collisions") for r in ok)
        lines += [
            f"runs: {len(ok)} ok, {len(g) - len(ok)} failed (seeds {', '.join(map(str, seeds))}); "
            f"collisions: {sum(int(r['collisions'] or 0) for r in ok)} in total"
            + (f", median {_g(coll['median'])} per run" if coll else ""),
            "",
        ]
        if not ok:
            lines += ["no successful run.", ""]
            continue
        lines += ["| metric | median | min | max | IQR | n |", "|---|---|---|---|---|---|"]
        for m in ("collisions", *_SUMMARY_METRICS):
            s = stats(r.get(m) for r in ok)
            if s is None:
                continue  # e.g. pose age of a centralized run
            lines.append(
                f"| {m} | {_g(s['median'])} | {_g(s['min'])} | {_g(s['max'])} | "
                f"{_g(s['q1'])}–{_g(s['q3'])} | {int(s['n'])} |"
            )
        lines.append("")
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        lines += ["## Failed runs", "", "| run | error |", "|---|---|"]
        lines += [f"| {_md(r['run_id'])} | {_md(r.get('error') or '')} |" for r in failed]
        lines.append("")
    return "\n".join(lines)


# --- figure ------------------------------------------------------------------------

PLOT_METRICS: tuple[tuple[str, str], ...] = (
    ("collisions", "collisions"),
    ("min_robot_distance", "min robot distance (m)"),
    ("settle_time_s", "settle time (s)"),
    ("rms_error_after_settle", "RMS error after settle (m)"),
    ("freeze_share", "freeze share"),
    ("pose_age_p99_ms", "pose age p99 (ms)"),
)


def plot(rows: Sequence[Mapping[str, Any]], varies: Sequence[Vary], path: str | Path) -> None:
    """sweep.png: each metric against the first varied key, one line per other combination.

    A line is the median over seeds; each seed is a dot and the band spans
    min–max. Non-numeric x values are placed as categories. Only ok runs count.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ok = [r for r in rows if r["status"] == "ok"]
    xkey = varies[0][0] if varies else None
    xvals = list(varies[0][1]) if varies else [None]
    numeric = all(_num(v) is not None for v in xvals)
    xpos = {i: (float(v) if numeric else float(i)) for i, v in enumerate(xvals)}
    rest = list(varies[1:])
    lines = list(itertools.product(*(vals for _, vals in rest))) or [()]

    fig = Figure(figsize=(13, 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3).ravel()
    for ax, (metric, title) in zip(axes, PLOT_METRICS, strict=True):
        drawn = False
        for li, combo in enumerate(lines):
            color = f"C{li % 10}"
            label = _label(rest, combo) if rest else None
            xs, med, lo, hi = [], [], [], []
            for i, xv in enumerate(xvals):
                g = [
                    r
                    for r in ok
                    if (xkey is None or _same(r.get(xkey), xv))
                    and _same_combo([r.get(k) for k, _ in rest], combo)
                ]
                vals = [x for x in (_num(r.get(metric)) for r in g) if x is not None]
                if not vals:
                    continue
                ax.scatter([xpos[i]] * len(vals), vals, s=12, color=color, alpha=0.5)
                xs.append(xpos[i])
                med.append(statistics.median(vals))
                lo.append(min(vals))
                hi.append(max(vals))
            if xs:
                drawn = True
                ax.plot(xs, med, "-o", color=color, label=label, markersize=4)
                ax.fill_between(xs, lo, hi, color=color, alpha=0.15, linewidth=0)
        if not drawn:
            note = "no data" + ("\n(only --runner run measures it)" if "pose_age" in metric else "")
            ax.text(0.5, 0.5, note, ha="center", va="center", transform=ax.transAxes)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xkey or "")
        ax.grid(alpha=0.3)
        if not numeric or xkey is None:
            ax.set_xticks([xpos[i] for i in range(len(xvals))])
            ax.set_xticklabels(["base" if v is None else str(v) for v in xvals])
        if rest and drawn and metric == PLOT_METRICS[0][0]:
            ax.legend(fontsize=8)
    n_seeds = len({r.get("seed") for r in ok})
    fig.suptitle(
        f"sweep: {len(ok)} ok runs over {n_seeds} seed(s); line = median, band = min–max",
        fontsize=11,
    )
    fig.savefig(path, dpi=110)
