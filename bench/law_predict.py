"""What `[agent] predict = "law"` costs a receiver per tick (docs/reckoning.md).

    .venv/bin/python bench/law_predict.py [--steps 2000] [--repeat 5]

On the paper scenario (15 robots), one `LawPredictor` is stepped one step per
tick, as an agent steps its copy: alone, then with a pose of each of the
14 others heard 10 steps late and 0.1 mm off, so that every one of them is a
correction (the worst case; under a fixed delay in lockstep none is). Beside
them, in the same repeat, one step of the reference simulator's loop
(`zenform simulate` with the dense pairs), the same numpy work on the same
15 robots. Medians over --repeat, measured one after the other in this run,
in µs per tick.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from zenform.config.scenario import load_scenario  # noqa: E402
from zenform.law.reckoning import LawPredictor  # noqa: E402
from zenform.law.simulate import law_model, simulate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    sc = load_scenario(ROOT / "scenarios" / "paper.toml", ['agent.predict="law"'])
    n, steps = sc.n_robots, a.steps
    rows: dict[str, list[float]] = {"advance": [], "corrections": [], "reference": []}
    for _ in range(a.repeat):
        law = LawPredictor(law_model(sc), 102)
        law.start(0, np.array(sc.poses, dtype=np.float64), np.ones(n, dtype=bool))
        law.advance(20)
        t = time.perf_counter()
        for k in range(21, 21 + steps):
            law.advance(k)
        rows["advance"].append((time.perf_counter() - t) / steps)
        t = time.perf_counter()
        for k in range(21 + steps, 21 + 2 * steps):
            at = law.at(k - 11)
            law.heard_all((j, k - 11, at[j, 0] + 1e-4, at[j, 1], at[j, 2]) for j in range(1, n))
            law.advance(k)
        rows["corrections"].append((time.perf_counter() - t) / steps)
        assert law.corrections == (n - 1) * steps
        t = time.perf_counter()
        simulate(sc, pair_finder="dense", steps=steps)
        rows["reference"].append((time.perf_counter() - t) / steps)
    med = {k: 1e6 * statistics.median(v) for k, v in rows.items()}
    table = Table(title=f"predict = law, paper scenario ({n} robots), median of {a.repeat}")
    table.add_column("per tick")
    table.add_column("µs", justify="right")
    table.add_column("/ reference step", justify="right")
    labels = {
        "advance": "the copy stepped once (LawPredictor.advance)",
        "corrections": "… with 14 poses heard, each a correction (heard_all)",
        "reference": "one step of zenform simulate's loop (dense pairs)",
    }
    for k, label in labels.items():
        table.add_row(label, f"{med[k]:.0f}", f"{med[k] / med['reference']:.2f}")
    Console().print(table)


if __name__ == "__main__":
    main()
