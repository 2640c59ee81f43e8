"""Steps per second of the reference simulator for N = 15, 100, 1000 robots,
and `zenform simulate scenarios/paper.toml` as a whole command split into its parts.

    .venv/bin/python bench/reference.py [--repeat 3] [--only command|steps]
    .venv/bin/python bench/reference.py --against OTHER_CHECKOUT [--repeat 6]

The command table: the whole command timed as a child process (wall and its
CPU time, user + system, which a busy shared machine inflates less), then its
parts, each repeat in fresh child processes so that every import is paid as
the command pays it: interpreter start and the command's imports (one child),
then in a second child simulate, write trajectory.npz, metrics, matplotlib's
import (zenform.outputs.report) and report.png (build, draw, PNG). The
command writes trajectory.npz on a second thread beside metrics and report,
so its parts add up to more than it takes; its report is drawn by two workers
forked before the loop (zenform/outputs/drawing.py), and the same command with
the report drawn in its own process, as before them, runs beside it in each
repeat (their ratio is the median of the pairs). The load average (1 min) before
and after the runs is in the title. Goal: the whole command ≤ 2 s.

N = 15 is the paper scenario itself (25,000 steps; goal: under 2 s wall).
Larger N: a grid formation 2.5 m apart with 7 obstacles per 15 robots (the
paper's ratio) between its points; see `scaled_scenario`.
Each row is the median of --repeat runs measured in this one process, dense
and Verlet side by side so their ratio is meaningful on a noisy machine.

--against: the whole command only, alternately in this checkout and another,
and the median of the paired differences with a bootstrap 95 % interval.

Each tree's own packages are byte-compiled first (`make bytecode`'s
compileall, `compile_tree`): the command as installed, where this machine's
PYTHONDONTWRITEBYTECODE would otherwise have it compile them at every start.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from launch.blas import single_threaded_blas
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


def packages(tree: Path) -> list[str]:
    """The project's top-level packages, as pyproject.toml lists them."""
    import tomllib

    find = tomllib.loads((tree / "pyproject.toml").read_text())["tool"]["setuptools"]
    return [name.rstrip("*") for name in find["packages"]["find"]["include"]]


def compile_tree(tree: Path) -> None:
    """The tree's packages byte-compiled, as `make bytecode` and pip's install do."""
    argv = [sys.executable, "-m", "compileall", "-q", *packages(tree)]
    subprocess.run(argv, cwd=tree, check=True, stdout=subprocess.DEVNULL)


def timed(sc: Scenario, finder: str, log_every: int, repeat: int) -> float:
    walls = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        simulate(sc, pair_finder=finder, log_every=log_every)
        walls.append(time.perf_counter() - t0)
    return statistics.median(walls)


def _child(
    argv: list[str], env: dict[str, str] | None = None, cwd: Path = ROOT
) -> tuple[float, float]:
    """Wall and CPU seconds (user + system) of a child process and its children.

    Waited for with a blocking wait4, not subprocess's wait(timeout=...), which
    polls in sleeps of up to 50 ms: every wall time came out up to 50 ms late,
    in steps of 50 ms. A timer kills a child that runs over 300 s.
    """
    quiet = subprocess.DEVNULL
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=quiet, stderr=quiet, cwd=cwd, env=env)
    killer = threading.Timer(300.0, proc.kill)
    killer.start()
    try:
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    finally:
        killer.cancel()
    proc.returncode = os.waitstatus_to_exitcode(status)  # reaped: Popen must not wait again
    if proc.returncode != 0:
        raise subprocess.CalledProcessError(proc.returncode, argv)
    return wall, usage.ru_utime + usage.ru_stime


def _timed_cpu(fn: Any) -> tuple[float, float, Any]:
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - t0, time.process_time() - c0, out


IMPORTS = "import launch.cli, launch.offline, zenform.law.simulate, zenform.outputs.results"
# The command with its report drawn in its own process, as before the workers
# (zenform/outputs/drawing.py): the same entry point with ReportWorkers.start
# answering None, as it does where processes cannot fork.
ONE_PROCESS = (
    "import sys, zenform.outputs.drawing as d; "
    "d.ReportWorkers.start = classmethod(lambda cls, *a, **kw: None); "
    "from launch.cli import main; sys.exit(main(sys.argv[1:]))"
)


def command_parts(out: Path) -> dict[str, tuple[float, float]]:
    """The command's parts after its imports, timed in this (fresh) process."""
    from zenform.outputs.metrics import compute_metrics

    out.mkdir(parents=True, exist_ok=True)
    sc = load_scenario(ROOT / "scenarios" / "paper.toml")
    rows: dict[str, tuple[float, float]] = {}
    wall, cpu, tr = _timed_cpu(lambda: simulate(sc))
    rows["simulate (the loop)"] = (wall, cpu)
    rows["write trajectory.npz"] = _timed_cpu(lambda: tr.save(out / "trajectory.npz"))[:2]
    wall, cpu, metrics = _timed_cpu(lambda: compute_metrics(tr, sc))
    rows["metrics"] = (wall, cpu)
    wall, cpu, mod = _timed_cpu(lambda: importlib.import_module("zenform.outputs.report"))
    rows["import matplotlib (report)"] = (wall, cpu)
    rows["report.png (build, draw, PNG)"] = _timed_cpu(
        lambda: mod.write_report(tr, sc, out / "report.png", metrics)
    )[:2]
    return rows


def command_table(repeat: int) -> Table:
    """`zenform simulate scenarios/paper.toml --out DIR --force`, whole and in parts."""
    paper = ROOT / "scenarios" / "paper.toml"
    exe = str(Path(sys.executable).with_name("zenform"))
    rows: dict[str, list[tuple[float, float]]] = {}
    compile_tree(ROOT)
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        # every row in the environment the command gives itself (launch/blas.py):
        # the one-process row imports numpy before it calls the console script
        env = single_threaded_blas(dict(os.environ))
        for _ in range(repeat):
            args = ["simulate", str(paper), "--out", str(out), "--force"]
            rows.setdefault("whole command", []).append(_child([exe, *args], env=env))
            one = [sys.executable, "-c", ONE_PROCESS, *args]
            rows.setdefault("whole command, report in one process", []).append(_child(one, env=env))
            imports = [sys.executable, "-c", IMPORTS]
            rows.setdefault("start + imports", []).append(_child(imports, env=env))
            res = Path(tmp) / "parts.json"
            child = [sys.executable, __file__, "--parts-child", str(Path(tmp) / "parts"), str(res)]
            _child(child, env=env)
            for name, wc in json.loads(res.read_text()).items():
                rows.setdefault(name, []).append((wc[0], wc[1]))
    load.append(os.getloadavg()[0])
    table = Table(
        title=f"zenform simulate scenarios/paper.toml (median of {repeat}, {os.cpu_count()} CPUs, "
        f"load {load[0]:.2f} before, {load[1]:.2f} after)"
    )
    for col in ("part", "wall s", "CPU s"):
        table.add_column(col, justify="right")
    med = {k: [statistics.median(x[j] for x in v) for j in (0, 1)] for k, v in rows.items()}
    wholes = ["whole command", "whole command, report in one process"]
    parts = [name for name in rows if name not in wholes]
    for name in [*wholes, *parts]:
        table.add_row(name, f"{med[name][0]:.3f}", f"{med[name][1]:.3f}")
    pairs = list(zip(rows[wholes[0]], rows[wholes[1]], strict=True))
    ratio = [statistics.median(a[j] / b[j] for a, b in pairs) for j in (0, 1)]
    table.add_row("whole / one process (median of pairs)", f"{ratio[0]:.2f}", f"{ratio[1]:.2f}")
    total = [sum(med[p][j] for p in parts) for j in (0, 1)]
    table.add_row("sum of parts", f"{total[0]:.3f}", f"{total[1]:.3f}")
    rest = [med["whole command"][j] - total[j] for j in (0, 1)]
    table.add_row("whole − parts (overlap < 0 < rest)", f"{rest[0]:+.3f}", f"{rest[1]:+.3f}")
    table.add_row("goal", "≤ 2", "")
    return table


def against_table(other: Path, repeat: int) -> Table:
    """The whole command of this checkout and of `other` (another checkout of
    zenform, e.g. `git worktree add /tmp/old HEAD~1`), run alternately with the
    same interpreter, each importing its own tree (PYTHONPATH): a change's
    effect measured side by side on a machine whose speed drifts."""
    trees = {"this tree": ROOT, f"{other}": other.resolve()}
    exe = str(Path(sys.executable).with_name("zenform"))
    rows: dict[str, list[tuple[float, float]]] = {name: [] for name in trees}
    for tree in trees.values():
        compile_tree(tree)
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeat):
            order = list(trees.items()) if i % 2 == 0 else list(trees.items())[::-1]
            for name, tree in order:
                paper = tree / "scenarios" / "paper.toml"
                argv = [exe, "simulate", str(paper), "--out", f"{tmp}/run", "--force"]
                env = dict(os.environ, PYTHONPATH=str(tree))
                rows[name].append(_child(argv, env=env, cwd=tree))
    table = Table(title=f"zenform simulate scenarios/paper.toml, {repeat} alternating runs each")
    for col in ("tree", "wall s, median", "each run", "CPU s, median"):
        table.add_column(col, justify="right")
    for name, runs in rows.items():
        walls = " ".join(f"{w:.2f}" for w, _ in runs)
        wall, cpu = (statistics.median(x[j] for x in runs) for j in (0, 1))
        table.add_row(name, f"{wall:.3f}", walls, f"{cpu:.2f}")
    # each run of this tree against the other's run beside it (the same minute
    # of a host whose speed drifts): their differences' median, a bootstrap
    # 95 % interval of it, and how many this tree won
    this, that = rows.values()
    diffs = [a[0] - b[0] for a, b in zip(this, that, strict=True)]
    rng = random.Random(0)
    boot = sorted(statistics.median(rng.choices(diffs, k=len(diffs))) for _ in range(2000))
    won = sum(d < 0 for d in diffs)
    table.add_row(
        "paired: this − other",
        f"{statistics.median(diffs):+.3f}",
        f"95 % CI [{boot[50]:+.3f}, {boot[1949]:+.3f}]; this faster in {won} of {len(diffs)}",
        "",
    )
    return table


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--steps",
        type=int,
        default=2000,
        help="steps for N = 100, and 1000 with Verlet lists (dense N = 1000: 100 steps)",
    )
    ap.add_argument("--only", choices=["command", "steps"], help="one of the two tables")
    ap.add_argument("--parts-child", nargs=2, metavar=("OUT", "JSON"), help=argparse.SUPPRESS)
    ap.add_argument(
        "--against",
        type=Path,
        metavar="TREE",
        help="only the whole command, alternately here and in another checkout",
    )
    args = ap.parse_args()
    if args.against:
        Console().print(against_table(args.against, args.repeat))
        return 0
    if args.parts_child:  # one repeat of the command's parts, in a fresh process
        res = command_parts(Path(args.parts_child[0]))
        Path(args.parts_child[1]).write_text(json.dumps(res))
        return 0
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
