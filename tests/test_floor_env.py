"""bench/floor.py's world and agents run as zenform's node processes do in realtime.

The floor is what zenform is measured against side by side (bench/runtime.py), so
its processes must get the same Zenoh runtime and priority as zenform's nodes.
It never imports zenform, so it holds a copy of the runtime string (the priority
comes from the launcher's stdlib-only launch/proc.py); these tests keep the copy
equal and check that the environment and priority reach a real child.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

from launch.proc import NODE_NICE
from zenform.transport.zenoh_bus import ONE_THREAD_RUNTIME, ZENOH_RUNTIME_ENV

FLOOR = Path(__file__).resolve().parent.parent / "bench" / "floor.py"


def _floor() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_floor", FLOOR)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_floor_copies_zenforms_node_settings() -> None:
    floor = _floor()
    assert floor.ONE_THREAD_RUNTIME == ONE_THREAD_RUNTIME
    assert floor.NODE_NICE == NODE_NICE  # its default priority: the launcher's, imported
    assert ZENOH_RUNTIME_ENV == "ZENOH_RUNTIME"
    src = FLOOR.read_text()
    assert "import zenform" not in src and "from zenform" not in src  # the floor stays bare


def test_node_env_sets_one_thread_unless_the_user_chose() -> None:
    floor = _floor()
    assert floor.node_env({"A": "1"}, True) == {"A": "1", "ZENOH_RUNTIME": ONE_THREAD_RUNTIME}
    assert floor.node_env({"A": "1"}, False) == {"A": "1"}
    mine = {"ZENOH_RUNTIME": "(rx: (worker_threads: 2))"}
    assert floor.node_env(mine, True) == mine


def test_set_priority_reaches_the_child() -> None:
    floor = _floor()
    assert floor.set_priority(0) is None
    # Lowering the priority needs no right, so this holds wherever the test runs.
    nice = os.getpriority(os.PRIO_PROCESS, 0) + 3
    out = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpriority(os.PRIO_PROCESS, 0))"],
        capture_output=True,
        text=True,
        timeout=30,
        start_new_session=True,
        preexec_fn=floor.set_priority(nice),
        check=True,
    )
    assert int(out.stdout) == min(nice, 19)
