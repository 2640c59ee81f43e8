"""Where an agent's tick goes: bench/agent_load.py's in-memory loop under py-spy.

    .venv/bin/pip install py-spy
    .venv/bin/py-spy record --nonblocking -r 997 -f raw -o tick.txt -- \\
        .venv/bin/python bench/tick_profile.py run [--ticks 1500] [--sleep 0.01]
    .venv/bin/python bench/tick_profile.py parts tick.txt --us <µs/tick that run printed>

`run` is agent_load.py's part 2 (robot 3 of the paper scenario, its odometry,
the leader and --neighbours neighbour poses per tick (14), thread CPU time of poll + tick)
for one configuration; `parts` splits the samples of AgentNode.poll/tick of a
py-spy raw profile into the parts of the table in docs/performance.md ("The agent's tick"), each
sample counted in the innermost frame that names a part, and scales the
shares to --us. --nonblocking: a sampler that stops the process at every
sample would itself make the caches cold.
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

PARTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "the law (repulsion, Assumption 2, eq 18)",
        (
            "repulsion",
            "control_step",
            "control_law",
            "freeze_step",
            "live_desired",
            "excitation",
            "repulsion1",
            "control_step1",
            "control_law1",
            "freeze_step1",
        ),
    ),
    ("input: wire.safe_decode", ("safe_decode",)),
    ("output: wire.encode", ("encode",)),
    ("output: bus publish", ("ZenohBus.publish", "InMemoryBus.publish")),
    ("input: bus ring → inbox", ("ZenohBus.pump", "InMemoryBus.pump")),
    ("pose-age histograms", ("Histogram.add",)),
    ("message objects (__init__)", ("__create_fn__.<locals>.__init__",)),
    (
        "spatial interest upkeep",
        ("AgentNode._forget_far", "AgentNode._follow", "AgentNode._before_command"),
    ),
    (
        "input: the agent's _handle/_input/_deliver",
        ("AgentNode._handle", "AgentNode._input", "AgentNode._deliver", "Inbox.drain"),
    ),
    ("compute's own lines (bodies, pose ages, telemetry)", ("AgentNode.compute",)),
    ("poll's own lines (own pose)", ("AgentNode.poll",)),
    ("tick's own lines", ("AgentNode.tick", "AgentNode._compute_now")),
    ("the serve loop (wait, schedule)", ("serve",)),
)
_PART_OF = {name: label for label, names in PARTS for name in names}
_ROOTS = {"AgentNode.poll", "AgentNode.tick", "serve"}


def parts(raw: Path) -> tuple[int, collections.Counter[str]]:
    """(samples, samples per part) of the tick's stacks in a py-spy raw file."""
    count: collections.Counter[str] = collections.Counter()
    total = 0
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        frames = [f.split(" (")[0] for f in stack.split(";")]
        if not _ROOTS.intersection(frames):
            continue
        label = next((_PART_OF[f] for f in reversed(frames) if f in _PART_OF), "other")
        count[label] += int(n)
        total += int(n)
    return total, count


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="the in-memory loop alone, for py-spy")
    r.add_argument("--ticks", type=int, default=1500)
    r.add_argument("--sleep", type=float, default=0.01, help="s between ticks (0.01: 100 Hz)")
    r.add_argument("--neighbours", type=int, default=14, help="neighbour poses per tick")
    p = sub.add_parser("parts", help="split a py-spy raw profile into the tick's parts")
    p.add_argument("raw", type=Path)
    p.add_argument("--us", type=float, default=None, help="µs per tick to scale the shares to")
    args = ap.parse_args()
    if args.cmd == "run":
        from agent_load import python_us_per_tick

        us = python_us_per_tick(args.sleep, args.neighbours, [], args.ticks)
        print(f"{us:.0f} µs/tick")
        return 0
    total, count = parts(args.raw)
    print(f"{total} samples in AgentNode.poll/tick")
    for label, n in count.most_common():
        us = f"{args.us * n / total:6.0f} µs" if args.us else ""
        print(f"{100 * n / max(total, 1):5.1f} % {us}  {label}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
