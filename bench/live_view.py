"""What worldsim's live view costs its stepping thread.

    .venv/bin/python bench/live_view.py [--seconds 20] [--repeat 3]

A loop steps at 100 Hz, as worldsim does on the paper scenario (dt = 0.01 s),
and hands the LiveView (zenform/nodes/world/view.py) every step, which makes a
frame of the 15 robots every 0.1 s into a run.rrd file in a temporary folder.
Per row: how long the view's `frame()` call holds the stepping thread, and how
late the loop wakes after its deadline (the odometry's lateness in worldsim),
beside the same loop without a view. Run it in two trees to compare them.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from zenform.config.scenario import load_scenario  # noqa: E402
from zenform.nodes.world.view import LiveView  # noqa: E402
from zenform.outputs.rerun_log import RerunLogger, new_recording_id  # noqa: E402

PAPER = ROOT / "scenarios" / "paper.toml"


def quantile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def run(with_view: bool, seconds: float, rrd: Path) -> tuple[list[float], list[float]]:
    """(frame() call s, wake lateness s) per step of one loop."""
    sc = load_scenario(PAPER)
    viz = RerunLogger(new_recording_id(), save_path=rrd) if with_view else None
    view = LiveView(viz, sc)
    view.start()
    n, dt = sc.n_robots, sc.dt
    pose, frozen = sc.poses.copy(), np.zeros(n, dtype=bool)
    cmd, leader = np.zeros((n, 2)), np.zeros(3)
    tel = [{"E_x": 0.1, "E_y": 0.2, "pose_age_ms": 5.0} for _ in range(n)]
    calls, late = [], []
    t0 = time.perf_counter() + 0.05
    for k in range(round(seconds / dt)):
        deadline = t0 + k * dt
        while (left := deadline - time.perf_counter()) > 0:
            time.sleep(left)
        late.append(time.perf_counter() - deadline)
        pose[:, 0] += 0.2 * dt  # the robots move: every frame is new data
        a = time.perf_counter()
        view.frame(k, pose, pose, frozen, cmd, leader, tel)
        calls.append(time.perf_counter() - a)
    view.close()
    return calls, late


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="s of stepping per run")
    ap.add_argument("--repeat", type=int, default=3, help="runs per row (medians shown)")
    args = ap.parse_args()
    rows: dict[str, list[list[float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):  # alternated: the machine's state is shared
            for with_view in (True, False):
                calls, late = run(with_view, args.seconds, Path(tmp) / f"run-{i}.rrd")
                name = "with the live view" if with_view else "no view"
                stats = [quantile(calls, 0.5), quantile(calls, 0.99), max(calls)]
                stats += [quantile(late, 0.5), quantile(late, 0.99), max(late)]
                rows.setdefault(name, []).append([1e3 * x for x in stats])
    table = Table(
        title=f"worldsim's stepping loop, 100 Hz, paper scenario (median of {args.repeat} runs "
        f"of {args.seconds:g} s, {Path(sys.executable).name})"
    )
    cols = ["frame() ms p50", "p99", "max", "late ms p50", "p99", "max"]
    table.add_column("loop")
    for c in cols:
        table.add_column(c, justify="right")
    for name, runs in rows.items():
        med = [statistics.median(r[j] for r in runs) for j in range(len(cols))]
        table.add_row(name, *(f"{x:.2f}" for x in med))
    Console().print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
