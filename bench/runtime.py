"""The distributed runtime under load: `zenform run` beside the bare-Zenoh floor.

    .venv/bin/python bench/runtime.py [--rows 15@100,30@100,50@50] [--triggers odom,timer]
                                      [--duration 20] [--all-to-all] [--no-floor]
                                      [--lockstep-ns 15] [--lockstep-steps 1000]
                                      [--quick] [--json FILE]

Everything runs one after the other in this one invocation (so the rows are
comparable on the same machine state):

* for every realtime row N@Hz and every agent trigger: zenform realtime at
  speed 1 over Zenoh (router in the launcher, worldsim, leader and one process
  per agent; spatial interest on, and with --all-to-all also off). "50 Hz" is
  dt = 0.02 s and "100 Hz" dt = 0.01 s: physics and control both at the rate;
  then right after it bench/floor.py, the same processes and message pattern
  in bare zenoh-python with a minimal agent (zenform's interest keys, the
  same trigger), so each zenform row has its floor beside it;
* lockstep over Zenoh for --lockstep-steps steps (dt = 0.01 s), and over the
  in-memory bus (`--transport memory`), for comparison only.

N = 15 is scenarios/paper.toml itself; other N the paper's layout scaled (a
ring with neighbours ≥ 2 m apart, a random start box behind a barrier of
obstacles 2.5 m apart); see `scaled_raw`. Every run is cut to --duration s of
simulation (lockstep: steps × dt).

CPU and RSS come from /proc/<pid>/stat and /proc/<pid>/status of the launcher
and every child in pids.json, sampled every --sample s and, following
events.jsonl, exactly at the stepping window's edges (run_started + the
realtime start delay, and run_finished); only the window's samples count.
PSS (/proc/<pid>/smaps_rollup) is read at the two edges only. The floor
measures itself the same way (bench/floor.py).

Goals (this 2-core machine): see REALTIME_GOALS, GOAL_STEPS_PER_S, GOAL_RSS_MB.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time
import tomllib
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import tomli_w
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/floor.py

from zenform.config.settings import RunSettings
from zenform.outputs.recording import read_events

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"
CLK_TCK = os.sysconf("SC_CLK_TCK")
KB_TO_MB = 1.0 / 1024  # VmRSS is in kB

# (N, Hz) → (p99 sense→act ms, missed %, total CPU % or None): the goals of this machine
REALTIME_GOALS: dict[tuple[int, float], tuple[float, float, float | None]] = {
    (15, 100.0): (5.0, 0.1, 100.0),
    (30, 100.0): (10.0, 1.0, None),
    (50, 50.0): (20.0, 1.0, None),
}
GOAL_STEPS_PER_S = 250.0
GOAL_RSS_MB = 50.0
GOAL_N = 15
FLOOR_LOCKSTEP_S = 8.0  # wall s of a floor lockstep row (it steps as fast as it can)

err = Console(stderr=True)


# --- scenarios -------------------------------------------------------------------


def scaled_raw(n: int) -> dict[str, Any]:
    """paper.toml with its layout scaled to n robots.

    Ring radius r = max(3, 1 / sin(π/n)) m, so neighbours are ≥ 2.0 m apart
    (paper: n = 15, r = 5, 2.08 m); a barrier of obstacles 2.5 m apart on
    x = −(r + 3) spanning y ∈ ±(r + 2); the robots start in a box behind it,
    x ∈ [−(r + 5) − L, −(r + 5)], y ∈ ±(r + 2), L sized for the paper's
    7.5 m² per robot. With r = 5 this is exactly paper.toml's layout (barrier on
    x = −8, 7 obstacles, box x ∈ [−18, −10], y ∈ ±7); N = 15 uses paper.toml.
    """
    raw = tomllib.loads(PAPER.read_text())
    r = round(max(3.0, 1.0 / math.sin(math.pi / n)) if n > 1 else 3.0, 3)
    half = round(r + 2.0, 3)
    length = round(max(4.0, 7.5 * n / (2 * half)), 3)
    x1 = -(r + 5.0)
    m = 2 * round(half / 2.5) + 1
    ys = [(k - (m - 1) / 2) * 2.5 for k in range(m)]
    raw["scenario"]["name"] = f"paper-scaled-{n}"
    raw["robots"]["ring"] = {"radius": r, "count": n}
    raw["robots"]["random_poses"] = {
        "x": [round(x1 - length, 3), x1],
        "y": [-half, half],
        "min_spacing": 1.3,
    }
    raw["obstacles"] = [{"position": [-(r + 3.0), y], "radius": 0.3, "range": 1.2} for y in ys]
    return raw


def scenario_file(n: int, workdir: Path) -> Path:
    if n == 15:
        return PAPER
    path = workdir / f"scenario-n{n}.toml"
    path.write_text(tomli_w.dumps(scaled_raw(n)))
    return path


# --- one run ---------------------------------------------------------------------


@dataclass
class Case:
    n: int
    mode: str  # realtime | lockstep
    transport: str  # zenoh | memory | floor (bench/floor.py) | floor-all (all-to-all)
    rate: float | None  # Hz (realtime); None in lockstep
    dt: float
    duration: float  # s of simulation
    # realtime agents: on their own timer ("timer"), or on their odometry ("odom");
    # lockstep floor agents: in their own thread ("thread"), or in callbacks ("callback")
    trigger: str = "timer"
    interest: bool = True
    # zenform's publications: "batch" (Zenoh may batch, the launcher's realtime
    # default) or "express" (each sent at once: --no-batch)
    publish: str = "batch"

    @property
    def slug(self) -> str:
        rate = f"-{self.rate:g}hz" if self.rate else ""
        extra = f"-{self.trigger}" + ("" if self.interest else "-all")
        extra += "" if self.publish == "batch" else f"-{self.publish}"
        return f"n{self.n}-{self.mode}-{self.transport}{rate}{extra}"

    @property
    def steps(self) -> int:
        return round(self.duration / self.dt)

    @property
    def label(self) -> str:
        if self.transport == "memory":
            return "lockstep in-memory"
        if self.transport.startswith("floor"):
            pattern = "interest" if self.transport == "floor" else "all-to-all"
            if self.mode == "lockstep":
                where = "agent thread" if self.trigger == "thread" else "in callbacks"
                return f"floor, lockstep, {pattern}, {where}"
            return f"floor, {pattern}, {self.trigger}"
        if self.mode == "realtime":
            pattern = "interest" if self.interest else "all-to-all"
            express = "" if self.publish == "batch" else f", {self.publish}"
            return f"zenform, {pattern}, {self.trigger}{express}"
        return self.mode


@dataclass
class Row:
    case: Case
    ok: bool = False
    reason: str = ""
    log_tail: str = ""
    notes: list[str] = field(default_factory=list)
    sense_act_ms: dict[str, Any] = field(default_factory=dict)
    missed: int | None = None
    ticks: int | None = None
    missed_pct: float | None = None
    steps_done: int | None = None
    stepping_wall_s: float | None = None
    steps_per_s: float | None = None
    cpu_pct: dict[str, float] = field(default_factory=dict)  # process name → % of one core
    rss_mb: dict[str, float] = field(default_factory=dict)  # process name → max MB sampled
    pss_mb: dict[str, float] = field(default_factory=dict)  # process name → PSS MB at the edges
    cpu_agent_median: float | None = None
    cpu_total: float | None = None
    rss_agent_median: float | None = None
    rss_agent_max: float | None = None
    pss_agent_median: float | None = None
    goals: list[tuple[str, bool]] = field(default_factory=list)


def _proc_sample(pid: int, pss: bool = False) -> tuple[int, int, int | None] | None:
    """(utime + stime in clock ticks, VmRSS kB, Pss kB or None) of pid; None if gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    rest = stat[stat.rindex(")") + 2 :].split()
    ticks = int(rest[11]) + int(rest[12])  # fields 14, 15: utime, stime
    rss = next((int(ln.split()[1]) for ln in status.splitlines() if ln.startswith("VmRSS:")), 0)
    pss_kb = None
    if pss:  # smaps_rollup walks the page tables: only at the window's edges
        with contextlib.suppress(OSError, ValueError, IndexError):
            rollup = Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()
            pss_kb = next(int(ln.split()[1]) for ln in rollup if ln.startswith("Pss:"))
    return ticks, rss, pss_kb


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _read_pids(path: Path) -> dict[str, int]:
    try:
        return {str(k): int(v) for k, v in json.loads(path.read_text()).items()}
    except (OSError, ValueError, AttributeError):
        return {}


@dataclass
class Sample:
    wall: float
    name: str
    ticks: int
    rss_kb: int
    pss_kb: int | None
    edge: bool  # taken at the stepping window's start or end


class Sampler(threading.Thread):
    """Samples CPU ticks and RSS of the launcher and every child in pids.json.

    Every `every` s, and at once at the stepping window's edges: it follows
    events.jsonl (line-buffered) and samples `delay` s after run_started (the
    realtime start delay) and as soon as run_finished appears, so the CPU
    figures cover the stepping window even when it lasts under a second.
    """

    def __init__(self, launcher_pid: int, run_dir: Path, every: float, delay: float) -> None:
        super().__init__(daemon=True)
        self.launcher_pid, self.run_dir = launcher_pid, run_dir
        self.every, self.delay = every, delay
        self.samples: list[Sample] = []
        self.stop = threading.Event()
        self._offset, self._partial = 0, ""
        self.started: float | None = None  # wall of run_started, as events.jsonl has it
        self.finished: float | None = None

    def _follow_events(self) -> None:
        try:
            with open(self.run_dir / "events.jsonl", encoding="utf-8") as f:
                f.seek(self._offset)
                text = f.read()
                self._offset = f.tell()
        except OSError:
            return
        lines = (self._partial + text).split("\n")
        self._partial = lines.pop()
        for line in lines:
            with contextlib.suppress(ValueError):
                ev = json.loads(line)
                if ev.get("kind") == "run_started" and self.started is None:
                    self.started = float(ev["wall"])
                elif ev.get("kind") == "run_finished" and self.finished is None:
                    self.finished = float(ev["wall"])

    def _sample(self, edge: bool) -> None:
        pids = {"launcher": self.launcher_pid, **_read_pids(self.run_dir / "pids.json")}
        for name, pid in pids.items():
            s = _proc_sample(pid, pss=edge)
            if s is not None:
                self.samples.append(Sample(time.time(), name, *s, edge=edge))

    def run(self) -> None:
        next_at, start_done = 0.0, False
        while not self.stop.is_set():
            self._follow_events()
            now = time.time()
            if self.finished is not None:
                self._sample(edge=True)
                return
            if not start_done and self.started is not None and now >= self.started + self.delay:
                self._sample(edge=True)
                start_done, next_at = True, now + self.every
            elif now >= next_at:
                self._sample(edge=False)
                next_at = now + self.every
            self.stop.wait(0.02)


def _kill_leftovers(proc: subprocess.Popen[bytes], pids_file: Path, namespace: str) -> list[str]:
    """SIGKILL whatever of this run is still alive; returns the names killed.

    Candidates: the launcher's process group, the children in pids.json and any
    process whose command line carries this run's unique namespace (a child
    started before pids.json was written). Each node child is a group leader
    (the launcher starts them with start_new_session); a pid is only killed if
    its command line still carries the namespace (no pid reuse accidents).
    """
    killed = []
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=10)
        killed.append("launcher")
    candidates = _read_pids(pids_file)
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            pid = int(entry.name)
            if pid not in candidates.values() and namespace in _cmdline(pid):
                candidates[f"pid {pid}"] = pid
    for name, pid in candidates.items():
        if namespace not in _cmdline(pid):
            continue  # gone (or the pid is someone else's now)
        try:
            os.killpg(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)
        killed.append(name)
    return killed


def _tail(path: Path, lines: int = 12) -> list[str]:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return []
    return [ln for ln in text.splitlines() if ln.strip()][-lines:]


FAILURE_LINE = re.compile(
    r"\b\w*(Error|Exception)\b|Traceback|^\s*error:|timed? ?out|failed|killed|no agent", re.I
)


def _failure_reason(run_dir: Path, launcher_log: Path, rc: int | None) -> tuple[str, str]:
    """(one-line reason, log tail) from the launcher's output and the run's logs."""
    logs = [launcher_log]
    logs_dir = run_dir / "logs"
    if logs_dir.is_dir():
        logs += sorted(logs_dir.glob("*.log"), key=lambda p: (p.name != "worldsim.log", p.name))
    reason = ""
    tails = []
    for log in logs:
        tail = _tail(log)
        if tail:
            tails.append(f"--- {log.relative_to(run_dir.parent)} ---\n" + "\n".join(tail))
        hits = [ln for ln in tail if FAILURE_LINE.search(ln) and not ln.lstrip().startswith("│")]
        if hits and not reason:
            reason = f"{log.stem}: {hits[-1].strip()}"
    if not reason:
        for log in logs:
            tail = _tail(log, 1)
            if tail:
                reason = f"{log.stem}: {tail[-1].strip()}"
                break
    rc_text = f"exit {rc}" if rc is not None else "no exit"
    return f"{rc_text}; {reason}" if reason else rc_text, "\n\n".join(tails)


def run_case(case: Case, scenario: Path, root: Path, timeout: float, every: float) -> Row:
    row = Row(case)
    work = root / case.slug
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    run_dir = work / "run"
    pids_file = run_dir / "pids.json"
    launcher_log = work / "launcher.log"
    namespace = f"zenform/bench-{uuid.uuid4().hex[:12]}"
    argv = [
        sys.executable, "-m", "launch.cli", "run", str(scenario),
        "--out", str(run_dir), "--run-mode", case.mode, "--speed", "1",
        "--quiet", "--no-rerun", "--no-report", "--namespace", namespace,
        "--transport", case.transport,
        "--set", f"scenario.duration={case.duration:g}", "--set", f"scenario.dt={case.dt:g}",
    ]  # fmt: skip
    if case.rate:
        argv += ["--control-rate", f"{case.rate:g}"]
    argv += ["--set", f'runtime.trigger="{case.trigger}"']
    argv += ["--set", f"runtime.interest={str(case.interest).lower()}"]
    if case.mode == "realtime":
        argv += ["--batch" if case.publish == "batch" else "--no-batch"]
    env = dict(os.environ)  # BLAS single-threaded: the launcher sets it (launch/blas.py)
    env["COLUMNS"] = "200"  # rich in the launcher: long error lines unwrapped in its log
    rc: int | None = None
    with open(launcher_log, "wb") as log:
        proc = subprocess.Popen(
            argv,
            cwd=ROOT,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        delay = RunSettings().start_delay if case.mode == "realtime" else 0.0
        sampler = Sampler(proc.pid, run_dir, every, delay)
        sampler.start()
        try:
            try:
                rc = proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                row.notes.append(f"timed out after {timeout:.0f} s")
                # SIGTERM: the launcher stops worldsim first, which writes what it has
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    rc = proc.wait(timeout=40)
        finally:
            sampler.stop.set()
            sampler.join(timeout=5)
            left = _kill_leftovers(proc, pids_file, namespace)
            if left:
                row.notes.append(f"killed left-over {', '.join(left)}")
    _analyse(row, run_dir, sampler.samples)
    if rc != 0 and row.ok:
        row.ok = False
    if not row.ok:
        reason, tail = _failure_reason(run_dir, launcher_log, rc)
        row.reason = "; ".join(filter(None, [row.reason, *row.notes, reason]))
        row.log_tail = tail
    return row


def _analyse(row: Row, run_dir: Path, samples: list[Sample]) -> None:
    case = row.case
    events = read_events(run_dir)
    started = next((e for e in events if e.get("kind") == "run_started"), None)
    finished = next((e for e in events if e.get("kind") == "run_finished"), None)
    if started is None or finished is None:
        row.reason = "no run_started" if started is None else "no run_finished"
        return
    without = [e for e in events if e.get("kind") == "start_without"]
    if without:
        row.notes.append(f"started without robots {without[0].get('robots')}")
    t0, t1 = float(started["wall"]), float(finished["wall"])
    if case.mode == "realtime":
        t0 += RunSettings().start_delay  # the run's clock starts this much after run_started
    row.steps_done = round(float(finished.get("t", 0.0)) / case.dt)
    row.stepping_wall_s = t1 - t0
    if row.stepping_wall_s > 0:
        row.steps_per_s = row.steps_done / row.stepping_wall_s
    if row.steps_done < case.steps:
        row.notes.append(f"ended at step {row.steps_done} of {case.steps}")
    sim = row.steps_done * case.dt
    if case.mode == "realtime" and t1 - t0 > 1.05 * sim + 0.2:
        row.notes.append(f"{sim:g} s of sim took {t1 - t0:.1f} s wall")

    lat_path = run_dir / "latency.json"
    if not lat_path.exists():
        row.reason = "no latency.json"
        return
    lat = json.loads(lat_path.read_text())
    row.sense_act_ms = lat.get("sense_act_ms", {})
    agents = lat.get("agents", {})
    silent = [i for i, a in agents.items() if not a.get("summary_received")]
    if silent:
        row.notes.append(f"{len(silent)} agent(s) sent no summary")
    row.missed = int(lat.get("missed_deadlines_total") or 0)
    row.ticks = sum(int(a.get("ticks") or 0) for a in agents.values())
    if case.mode == "realtime" and row.ticks:
        row.missed_pct = 100.0 * row.missed / row.ticks
    for key in ("step_timeouts", "watchdog_stops"):
        if lat.get(key):
            row.notes.append(f"{key}={lat[key]}")

    # CPU % of one core per process over the stepping window (between the edge
    # samples; a process gone before the end: up to its last sample); RSS: the
    # largest VmRSS sampled in it; PSS: the larger of the two edge samples
    edges = [x.wall for x in samples if x.edge]
    lo = min(edges) if edges else t0
    hi = max(edges) if len(edges) > 1 else t1
    by_name: dict[str, list[Sample]] = {}
    for x in samples:
        if lo <= x.wall <= hi:
            by_name.setdefault(x.name, []).append(x)
    for name, ss in by_name.items():
        row.rss_mb[name] = max(x.rss_kb for x in ss) * KB_TO_MB
        pss = [x.pss_kb for x in ss if x.pss_kb is not None]
        if pss:
            row.pss_mb[name] = max(pss) * KB_TO_MB
        if len(ss) >= 2 and ss[-1].wall - ss[0].wall > 0.05:
            cpu = (ss[-1].ticks - ss[0].ticks) / CLK_TCK / (ss[-1].wall - ss[0].wall)
            row.cpu_pct[name] = 100.0 * cpu
    if row.cpu_pct:
        row.cpu_total = sum(row.cpu_pct.values())
    agent_cpu = [v for k, v in row.cpu_pct.items() if k.startswith("agent-")]
    agent_rss = [v for k, v in row.rss_mb.items() if k.startswith("agent-")]
    if agent_cpu:
        row.cpu_agent_median = statistics.median(agent_cpu)
    agent_pss = [v for k, v in row.pss_mb.items() if k.startswith("agent-")]
    if agent_pss:
        row.pss_agent_median = statistics.median(agent_pss)
    if agent_rss:
        row.rss_agent_median = statistics.median(agent_rss)
        row.rss_agent_max = max(agent_rss)
    if case.transport == "zenoh" and len(agent_rss) < case.n:
        row.notes.append(f"sampled {len(agent_rss)}/{case.n} agents (run too short?)")
    row.ok = True


def run_floor_case(case: Case) -> Row:
    """The same pattern without zenform (bench/floor.py), as a row of this table."""
    import floor  # bench/ is on sys.path: this script's own folder

    row = Row(case)
    lockstep = case.mode == "lockstep"
    try:
        r = floor.run_floor(
            case.n,
            1.0 / case.dt,
            FLOOR_LOCKSTEP_S if lockstep else case.duration,
            interest=case.transport == "floor",
            odom_trigger=case.trigger == "odom",
            lockstep=lockstep,
            in_callback=case.trigger == "callback",
        )
    except Exception as exc:  # a failed floor run is a row that says why
        row.reason = f"{type(exc).__name__}: {exc}"
        return row
    if lockstep:
        row.steps_per_s = r["steps_per_s"]
    row.sense_act_ms = {"p50": r["p50_ms"], "p99": r["p99_ms"], "max": r["max_ms"]}
    row.missed_pct, row.cpu_total = r["missed_pct"], r["cpu_total_pct"]
    row.cpu_agent_median = r.get("cpu_agent_pct_median")
    row.rss_agent_median, row.rss_agent_max = r["rss_agent_mb_median"], r["rss_agent_mb_max"]
    row.ok = True
    return row


def judge(row: Row) -> None:
    c = row.case
    if not row.ok or c.transport != "zenoh":
        return
    p99 = row.sense_act_ms.get("p99")
    goal = REALTIME_GOALS.get((c.n, c.rate or 0.0)) if c.mode == "realtime" else None
    if goal is not None:
        g_p99, g_miss, g_cpu = goal
        row.goals.append((f"p99≤{g_p99:g}ms", p99 is not None and p99 <= g_p99))
        pct = row.missed_pct
        row.goals.append((f"miss<{g_miss:g}%", pct is not None and pct < g_miss))
        if g_cpu is not None:
            cpu = row.cpu_total
            row.goals.append((f"CPU≤{g_cpu:g}%", cpu is not None and cpu <= g_cpu))
    if c.mode == "lockstep" and c.n == GOAL_N:
        sps = row.steps_per_s
        row.goals.append(
            (f"≥{GOAL_STEPS_PER_S:g} st/s", sps is not None and sps >= GOAL_STEPS_PER_S)
        )
    mx = row.rss_agent_max
    row.goals.append((f"RSS≤{GOAL_RSS_MB:g}MB", mx is not None and mx <= GOAL_RSS_MB))


# --- output ----------------------------------------------------------------------


def _f(v: float | None, fmt: str = "{:.2f}") -> str:
    # None or NaN: not measured (a floor row's misses, a lockstep floor's latency)
    return "—" if v is None or v != v else fmt.format(v)


def table(rows: list[Row]) -> Table:
    t = Table(title="zenform distributed runtime (one run per row, all in this invocation)")
    cols = [
        ("N", "right"), ("Hz", "right"), ("mode", "left"),
        ("s→a p50\nms", "right"), ("s→a p99\nms", "right"),
        ("missed", "right"), ("missed\n%", "right"),
        ("CPU %\n/agent", "right"), ("CPU %\ntotal", "right"),
        ("RSS MB\n/agent", "right"), ("RSS MB\nmax", "right"), ("PSS MB\n/agent", "right"),
        ("steps/s", "right"), ("goal", "left"),
    ]  # fmt: skip
    for name, justify in cols:
        t.add_column(name, justify=justify)  # type: ignore[arg-type]
    for k, r in enumerate(rows, 1):
        c = r.case
        hz = f"{c.rate:g}" if c.rate else "—"
        mark = f" [yellow]({k})[/yellow]" if r.notes and r.ok else ""
        if not r.ok:
            t.add_row(str(c.n), hz, c.label, *["—"] * 10, f"[red]FAILED ({k})[/red]")
            continue
        lockstep = c.mode == "lockstep"
        memory = c.transport == "memory"
        goal = " ".join(f"[green]{g} ✓[/green]" if ok else f"[red]{g} ✗[/red]" for g, ok in r.goals)
        t.add_row(
            str(c.n),
            hz,
            c.label + mark,
            "—" if memory else _f(r.sense_act_ms.get("p50")),  # memory: a fake clock
            "—" if memory else _f(r.sense_act_ms.get("p99")),
            "—" if lockstep else _f(r.missed, "{:d}"),
            "—" if lockstep else _f(r.missed_pct, "{:.3f}"),
            "—" if memory else _f(r.cpu_agent_median, "{:.1f}"),
            _f(r.cpu_total, "{:.0f}"),
            "—" if memory else _f(r.rss_agent_median, "{:.1f}"),
            _f(r.rss_mb.get("launcher") if memory else r.rss_agent_max, "{:.1f}"),
            _f(r.pss_mb.get("launcher") if memory else r.pss_agent_median, "{:.1f}"),
            _f(r.steps_per_s, "{:,.0f}") if lockstep else "—",
            goal or "—",
        )
    return t


LEGEND = """\
Hz: control rate = physics rate (50 Hz: dt = 0.02 s, 100 Hz: dt = 0.01 s); lockstep: dt = 0.01 s.
realtime: speed 1 over Zenoh; lockstep: over Zenoh; "in-memory": --transport memory, every node
  in the launcher's one process (comparison only; its latency is on a fake clock: not shown).
s→a: sense→act on worldsim's clock, odometry published → command latched, all agents pooled
  (lockstep rows: the response within a step, for reference).
missed: missed control deadlines summed over agents (ticks ending late, or skipped);
  %: of the agents' ticks.
CPU %: of one core ({cpus} cores = {full} %), over the stepping window (run_started + start
  delay → run_finished); /agent: median over the agent processes; total: launcher (router) +
  worldsim + leader + agents (in-memory: the one process).
RSS MB/agent: median over agents of each agent's largest VmRSS sampled in the window; max: the
  largest agent (in-memory: the one process). PSS MB/agent: median proportional set size
  (shared pages split among the processes mapping them), the larger of the window's two ends.
steps/s: lockstep steps / (run_finished − run_started) wall s.
floor: bench/floor.py, the same processes and messages in bare zenoh-python with a minimal agent
  (interest: zenform's cell keys; odom/timer: the agents' trigger), run right after the zenform
  row it follows, so the two compare on the same machine state.
  Floor lockstep rows (world, leader, agents, each step's odometry → poses → commands
  chain, lossless and express as zenform's lockstep): "agent thread" wakes the agent's own
  thread per message as zenform's nodes do, "in callbacks" works in the subscriber callbacks.
Goals: N=15 at 100 Hz p99 ≤ 5 ms, < 0.1 % missed, total CPU ≤ 100 %; N=30 at 100 Hz p99 ≤ 10 ms,
  < 1 % missed; N=50 at 50 Hz p99 ≤ 20 ms, < 1 % missed; lockstep (Zenoh) N=15 ≥ 250 steps/s;
  RSS ≤ 50 MB for every agent process (checked on the max column).
RUST_BACKTRACE in this run: {rb}.
Load average before the runs: {load}."""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--rows",
        default="15@100,30@100,50@50",
        help="realtime rows as N@Hz (default: the goals' 15@100,30@100,50@50)",
    )
    ap.add_argument(
        "--triggers", default="odom,timer", help="agent triggers per realtime row (odom,timer)"
    )
    ap.add_argument("--no-floor", action="store_true", help="skip the bench/floor.py rows")
    ap.add_argument(
        "--all-to-all", action="store_true", help="also zenform without spatial interest"
    )
    ap.add_argument(
        "--publish",
        default="batch",
        help="zenform's realtime publications, one row each: batch (Zenoh batches, the "
        "launcher's default), express (each sent at once); e.g. batch,express",
    )
    ap.add_argument("--lockstep-ns", default="15", help="lockstep rows' agent counts (15)")
    ap.add_argument("--duration", type=float, default=20.0, help="s of simulation per realtime run")
    ap.add_argument("--lockstep-steps", type=int, default=1000, help="steps per lockstep run")
    ap.add_argument("--no-lockstep", action="store_true", help="realtime rows only")
    ap.add_argument("--no-memory", action="store_true", help="skip the in-memory lockstep rows")
    ap.add_argument("--quick", action="store_true", help="smoke test: N = 3, 5 s, 200 steps")
    ap.add_argument("--sample", type=float, default=0.5, help="CPU/RSS sampling period, s")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "bench-runtime", help="run folders")
    ap.add_argument("--timeout", type=float, default=None, help="wall s allowed per run")
    ap.add_argument("--json", type=Path, default=None, metavar="FILE", help="also dump the rows")
    args = ap.parse_args()
    rt_rows = [(int(a), float(b)) for a, b in (x.split("@") for x in args.rows.split(",") if x)]
    triggers = [x for x in args.triggers.split(",") if x]
    publishes = [x for x in args.publish.split(",") if x]
    for x in publishes:
        if x not in ("batch", "express"):
            ap.error(f'--publish "{x}": expected batch or express (comma-separated)')
    lock_ns = [int(x) for x in args.lockstep_ns.split(",") if x.strip()]
    duration, steps = args.duration, args.lockstep_steps
    if args.quick:
        rt_rows, lock_ns, duration, steps = [(3, 50.0)], [3], 5.0, min(steps, 200)

    # a SIGTERM must still reach the finally blocks that kill the runs
    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    args.out.mkdir(parents=True, exist_ok=True)
    cases: list[Case] = []
    for n, r in rt_rows:
        for trig in triggers:
            for pub in publishes:
                cases.append(Case(n, "realtime", "zenoh", r, 1.0 / r, duration, trig, publish=pub))
            if args.all_to_all:
                cases.append(Case(n, "realtime", "zenoh", r, 1.0 / r, duration, trig, False))
            if not args.no_floor:
                cases.append(Case(n, "realtime", "floor", r, 1.0 / r, duration, trig))
                if args.all_to_all:
                    cases.append(Case(n, "realtime", "floor-all", r, 1.0 / r, duration, trig))
    for n in [] if args.no_lockstep else lock_ns:
        cases.append(Case(n, "lockstep", "zenoh", None, 0.01, steps * 0.01))
        if not args.no_floor:  # the floor's lockstep: its agents as zenform's, then in callbacks
            for where in ("thread", "callback"):
                cases.append(Case(n, "lockstep", "floor", None, 0.01, steps * 0.01, where))
        if not args.no_memory:
            cases.append(Case(n, "lockstep", "memory", None, 0.01, steps * 0.01))
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    rows: list[Row] = []
    try:
        for k, case in enumerate(cases, 1):
            scenario = scenario_file(case.n, args.out)
            # start-up (imports, N processes on 2 cores, worldsim's 60 s start timeout) + run
            budget = args.timeout or (
                90.0 + (case.duration if case.mode == "realtime" else case.steps / 25.0)
            )
            rate = f"{case.rate:g} Hz" if case.rate else ""
            err.print(f"[{k}/{len(cases)}] N={case.n} {case.label} {rate}", end=" … ")
            t = time.monotonic()
            if case.transport.startswith("floor"):
                row = run_floor_case(case)
            else:
                row = run_case(case, scenario, args.out, budget, args.sample)
            judge(row)
            rows.append(row)
            err.print("ok" if row.ok else "[red]failed[/red]", f"({time.monotonic() - t:.0f} s)")
    except KeyboardInterrupt:
        err.print("[yellow]interrupted: the rows so far[/yellow]")
    out = Console(width=None if sys.stdout.isatty() else 140)
    out.print(table(rows))
    cpus = os.cpu_count() or 1
    rb = os.environ.get("RUST_BACKTRACE")
    rb_text = f"{rb} (this shell's)" if rb is not None else "unset"
    out.print(
        LEGEND.format(cpus=cpus, full=100 * cpus, load=load, rb=rb_text),
        markup=False,
        highlight=False,
    )
    for k, r in enumerate(rows, 1):
        if not r.ok:
            out.print(f"({k}) {r.case.slug} FAILED: {r.reason}", markup=False, highlight=False)
        elif r.notes:
            out.print(f"({k}) {r.case.slug}: {'; '.join(r.notes)}", markup=False, highlight=False)
    for r in rows:
        if not r.ok and r.log_tail:
            err.print(f"{r.case.slug}: log tail\n{r.log_tail}", markup=False, highlight=False)
    if args.json:
        dump = {
            "cpus": os.cpu_count(),
            "loadavg_before": load,
            "args": {k: str(v) for k, v in vars(args).items()},
            "rows": [
                {
                    **asdict(r),
                    "case": {**asdict(r.case), "slug": r.case.slug},
                    "goals": dict(r.goals),
                }
                for r in rows
            ],
        }
        args.json.write_text(json.dumps(dump, indent=2, default=str))
    return 0 if rows and all(r.ok for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
