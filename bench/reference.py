"""Steps per second of the reference simulator for N = 15, 100, 1000 robots.

    .venv/bin/python bench/reference.py [--repeat 3]

N = 15 is the paper scenario itself (25,000 steps; goal: under 2 s wall).
Larger N: a grid formation 2.5 m apart with 7 obstacles per 15 robots (the
paper's ratio) between its points; see `scaled_scenario`.
Each row is the median of --repeat runs measured in this one process, dense
and Verlet side by side so their ratio is meaningful on a noisy machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--steps", type=int, default=2000, help="steps for N = 100 and 1000")
    args = ap.parse_args()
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
