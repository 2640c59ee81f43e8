"""Steps per second of the reference simulator for N = 15, 100, 1000 robots,
and `zenform simulate scenarios/paper.toml` as a whole command split into its parts.

    .venv/bin/python bench/reference.py [--repeat 3] [--only command|steps]

The command table: the whole command timed as a child process (wall and its
CPU time, which a busy shared machine inflates less), then its parts in this
process: interpreter start and imports (a child importing what the command
imports), simulate, write trajectory.npz, metrics, report.png (matplotlib's
import included). Goal: the whole command under 2 s.

N = 15 is the paper scenario itself (25,000 steps; goal: under 2 s wall).
Larger N: a grid formation 2.5 m apart with 7 obstacles per 15 robots (the
paper's ratio) between its points; see `scaled_scenario`.
Each row is the median of --repeat runs measured in this one process, dense
and Verlet side by side so their ratio is meaningful on a noisy machine.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from zenform.config.scenario import Scenario, load_scenario, parse_scenario
from zenform.config.seeding import rng_for
from zenform.law.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent


def scaled_scenario(n: int, steps: int, seed: int = 1) -> Scenario:
    """n robots in a 2.5 m grid formation, each started within 0.5 m of its goal.

    Obstacles sit between formation points (≥ 1.77 m from any goal, so
    Assumption 1 holds), 7 per 15 robots as in the paper; the formation then
    sweeps through them at the leader's 0.2 m/s. (A start far from the goals
    drives the unsaturated law at tens of m/s, which measures the rebuild
    rate of a chaotic transient rather than a formation.)
    """
    side = int(np.ceil(np.sqrt(n)))
    gx, gy = np.meshgrid(np.arange(side), np.arange(side))
    disp = (np.column_stack([gx.ravel(), gy.ravel()])[:n] - (side - 1) / 2) * 2.5
    m = max(1, round(7 * n / 15))
    rng = rng_for(seed, "bench")
    poses = np.column_stack(
        [disp + rng.uniform(-0.5, 0.5, disp.shape), rng.uniform(-np.pi, np.pi, n)]
    )
    cells = (np.column_stack([gx.ravel(), gy.ravel()]) - (side - 1) / 2) * 2.5 + 1.25
    obs = cells[rng.choice(cells.shape[0], size=min(m, cells.shape[0]), replace=False)]
    raw: dict[str, Any] = {
        "scenario": {"name": f"bench-{n}", "duration": steps * 0.01, "dt": 0.01, "seed": seed},
        "leader": {"pose": [0.0, 0.0, 0.0], "segments": [{"duration": 1.0, "v": 0.2, "w": 0.0}]},
        "robots": {
            "radius": 0.3,
            "range": 1.2,
            "displacements": disp.tolist(),
            "poses": poses.tolist(),
        },
        "obstacles": [{"position": p.tolist(), "radius": 0.3, "range": 1.2} for p in obs],
    }
    return parse_scenario(raw)


def timed(sc: Scenario, finder: str, log_every: int, repeat: int) -> float:
    walls = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        simulate(sc, pair_finder=finder, log_every=log_every)
        walls.append(time.perf_counter() - t0)
    return statistics.median(walls)


def _child(argv: list[str]) -> tuple[float, float]:
    """Wall and CPU seconds (user + system) of a child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    quiet = subprocess.DEVNULL
    subprocess.run(argv, check=True, stdout=quiet, stderr=quiet, cwd=ROOT, timeout=300)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _timed_cpu(fn: Any) -> tuple[float, float, Any]:
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - t0, time.process_time() - c0, out


def command_table(repeat: int) -> Table:
    """`zenform simulate scenarios/paper.toml --out DIR --force`, whole and in parts."""
    from zenform.outputs.metrics import compute_metrics

    paper = ROOT / "scenarios" / "paper.toml"
    exe = str(Path(sys.executable).with_name("zenform"))
    imports = "import launch.cli, launch.offline, zenform.law.simulate, zenform.outputs.results"
    rows: dict[str, list[tuple[float, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        for _ in range(repeat):
            cmd = [exe, "simulate", str(paper), "--out", str(out), "--force"]
            rows.setdefault("whole command", []).append(_child(cmd))
            rows.setdefault("start + import", []).append(_child([sys.executable, "-c", imports]))
            sc = load_scenario(paper)
            wall, cpu, tr = _timed_cpu(lambda sc=sc: simulate(sc))
            rows.setdefault("simulate", []).append((wall, cpu))
            rows.setdefault("write npz", []).append(
                _timed_cpu(lambda tr=tr: tr.save(out / "trajectory.npz"))[:2]
            )
            wall, cpu, metrics = _timed_cpu(lambda tr=tr, sc=sc: compute_metrics(tr, sc))
            rows.setdefault("metrics", []).append((wall, cpu))

            def report(tr: Any = tr, sc: Any = sc, metrics: Any = metrics) -> None:
                from zenform.outputs.report import write_report

                write_report(tr, sc, out / "report.png", metrics)

            rows.setdefault("report", []).append(_timed_cpu(report)[:2])
    table = Table(title=f"zenform simulate paper.toml (median of {repeat}, {os.cpu_count()} CPUs)")
    for col in ("part", "wall s", "CPU s"):
        table.add_column(col, justify="right")
    parts = [name for name in rows if name != "whole command"]
    for name in ["whole command", *parts]:
        table.add_row(
            name,
            f"{statistics.median(w for w, _ in rows[name]):.3f}",
            f"{statistics.median(c for _, c in rows[name]):.3f}",
        )
    total = [sum(statistics.median(x[j] for x in rows[p]) for p in parts) for j in (0, 1)]
    table.add_row("sum of parts", f"{total[0]:.3f}", f"{total[1]:.3f}")
    table.add_row("goal", "≤ 2", "")
    return table


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--steps", type=int, default=2000, help="steps for N = 100 and 1000")
    ap.add_argument("--only", choices=["command", "steps"], help="one of the two tables")
    args = ap.parse_args()
    if args.only != "steps":
        Console().print(command_table(args.repeat))
    if args.only == "command":
        return 0
    table = Table(title="reference simulator (median of runs)")
    for col in ("N", "M", "finder", "steps", "wall s", "steps/s", "goal"):
        table.add_column(col, justify="right")
    paper = load_scenario(ROOT / "scenarios" / "paper.toml")
    rows = [(paper, "dense", 1, "25k steps < 2 s")]
    for n in (100, 1000):
        sc = scaled_scenario(n, args.steps)
        rows.append((sc, "dense", 10, ""))
        rows.append((sc, "verlet", 10, "≥ 2000 steps/s" if n == 1000 else ""))
    for sc, finder, every, goal in rows:
        if finder == "dense" and sc.n_robots >= 1000:
            sc = scaled_scenario(sc.n_robots, 100)  # dense N² is slow; fewer steps suffice
        wall = timed(sc, finder, every, args.repeat)
        table.add_row(
            str(sc.n_robots),
            str(sc.n_obstacles),
            finder,
            str(sc.n_steps),
            f"{wall:.3f}",
            f"{sc.n_steps / wall:,.0f}",
            goal,
        )
    Console().print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
