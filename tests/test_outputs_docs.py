"""docs/outputs.md against the folders real runs write: every file, array,
metrics.json and latency.json key and event kind a run writes is in its
tables, and every one the tables name is written by some run (or is marked as
written only in a case these runs do not make)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import ROOT, small_raw
from zenform.config.scenario import parse_scenario, write_scenario

DOC = (ROOT / "docs" / "outputs.md").read_text()
# written only in cases the runs below do not make, each said so in its row
ONLY_SOMETIMES = {
    "metrics": {
        "diverged_time_s",
        "record_gaps",
        "record_missing_samples",
        "record_damaged_chunks",
        "error",
    },
    "files": {"logs/", "pids.json", "run.rrd", "run.mcap"},
}


def _section(title: str) -> str:
    """The text under heading `title` (## or a bold-free line ending in ':'), to the next ##."""
    start = DOC.index(title)
    nxt = DOC.find("\n## ", start + len(title))
    return DOC[start : nxt if nxt >= 0 else len(DOC)]


def _names(text: str, stop: str | None = None) -> list[str]:
    """The backticked first cells of the table rows in `text` (up to `stop`)."""
    if stop is not None:
        text = text[: text.index(stop)]
    return re.findall(r"^\| `([^`]+)`", text, flags=re.M)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from launch.cli import main

    tmp = tmp_path_factory.mktemp("outputs")
    raw = small_raw(n=3, duration=1.5, dt=0.02, obstacles=[[6.0, 6.0]])
    # late poses and send-on-delta: simulate then models sending (pose rates)
    raw["network"] = {"kinds": {"neighbour_pose": {"delay": 0.04}}}
    raw["agent"] = {"predict": "dead_reckoning", "publish_delta": 0.01}
    f = tmp / "s.toml"
    write_scenario(parse_scenario(raw), f)
    out = {k: tmp / k for k in ("simulate", "lockstep", "realtime")}
    assert main(["simulate", str(f), "--out", str(out["simulate"])]) == 0
    common = ["--transport", "memory", "--no-rerun", "--quiet"]
    assert main(["run", str(f), "--out", str(out["lockstep"]), *common]) == 0
    args = ["--run-mode", "realtime", "--speed", "4"]
    assert main(["run", str(f), "--out", str(out["realtime"]), *common, *args]) == 0
    return out


def _json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


def test_every_file_a_run_writes_is_in_the_table(runs: dict[str, Path]) -> None:
    table = _names(_section("# What a result folder holds"))
    listed = {n.strip() for row in table for n in row.split(",")}
    listed |= {"run.mcap"}  # the row names `run.rrd`, `run.mcap`
    written = {p.name + ("/" if p.is_dir() else "") for d in runs.values() for p in d.iterdir()}
    assert written - listed == set(), "written, not in docs/outputs.md"
    assert listed - written - ONLY_SOMETIMES["files"] == set(), "listed, written by no run"


def test_every_array_of_trajectory_npz_is_in_the_table(runs: dict[str, Path]) -> None:
    table = _names(_section("## trajectory.npz"))
    for d in runs.values():
        with np.load(d / "trajectory.npz") as z:
            assert sorted(z.files) == sorted(table), d.name


def test_every_metrics_key_is_in_the_table_and_every_row_is_written(
    runs: dict[str, Path],
) -> None:
    section = _section("## metrics.json")
    table = _names(section)
    written = {k for d in runs.values() for k in _json(d / "metrics.json")}
    assert written - set(table) == set(), "in metrics.json, not in docs/outputs.md"
    sometimes = ONLY_SOMETIMES["metrics"]
    assert set(table) - written == sometimes, "in docs/outputs.md, written by no run"
    for key in sometimes:  # each row says when it is written
        row = next(line for line in section.splitlines() if line.startswith(f"| `{key}`"))
        assert "only" in row, row
    # the keys the distributed runtime adds are not in a simulate run's
    sim = set(_json(runs["simulate"] / "metrics.json"))
    assert {"mode", "deterministic", "lost_messages"}.isdisjoint(sim)
    assert _json(runs["realtime"] / "metrics.json")["lost_messages"] == 0  # counted from seq
    assert _json(runs["simulate"] / "metrics.json")["pose_rate_hz"] is not None


def test_every_latency_key_is_in_the_tables(runs: dict[str, Path]) -> None:
    section = _section("## latency.json")
    top = _names(section, stop="`agents.<i>`, from")
    agents = _names(section[section.index("`agents.<i>`, from") :])
    for mode in ("lockstep", "realtime"):
        lat = _json(runs[mode] / "latency.json")
        assert sorted(lat) == sorted(top), mode
        for i, a in lat["agents"].items():
            assert sorted(a) == sorted(agents), (mode, i)
        assert sorted(lat["distributions"]) == ["pose_age_ms", "pose_age_sim_ms", "sense_act_ms"]
        for name in lat["distributions"]:
            assert f"`{name}`" in section


def test_every_event_kind_is_in_the_table(runs: dict[str, Path]) -> None:
    """Against the kinds the code can record (a run makes only some of them)."""
    table = _names(_section("## events.jsonl"))
    world = ROOT / "zenform" / "nodes" / "world"
    code = set(re.findall(r'_event\(\s*[^,]+,\s*"([a-z_]+)"', (world / "node.py").read_text()))
    code |= set(re.findall(r'"(fault(?:_end)?)"', (world / "events.py").read_text()))
    code |= set(re.findall(r'"(fault(?:_end)?)"', (world / "node.py").read_text()))
    assert sorted(table) == sorted(code)
    for mode in ("lockstep", "realtime"):
        lines = (runs[mode] / "events.jsonl").read_text().splitlines()
        events = [json.loads(line) for line in lines]
        assert {e["kind"] for e in events} <= set(table)
        assert all({"t", "wall", "kind"} <= set(e) for e in events)
        for e in events:  # each kind's fields as its row names them
            row = next(
                r for r in _section("## events.jsonl").splitlines() if f"| `{e['kind']}`" in r
            )
            fields = set(re.findall(r"`([a-z_]+)`", row.split("|")[2]))
            assert set(e) - {"t", "wall", "kind"} == fields, (e, row)


def test_a_sweep_folder_is_as_the_tables_say(tmp_path: Path) -> None:
    from launch.cli import main
    from zenform.experiments import sweep as sw

    f = tmp_path / "s.toml"
    write_scenario(parse_scenario(small_raw(n=2, duration=0.5, dt=0.05)), f)
    out = tmp_path / "sweep"
    args = ["sweep", str(f), "--vary", "control.c2=0.4,0.5", "--seeds", "1", "--out", str(out)]
    assert main([*args, "--quiet"]) == 0
    section = _section("## A sweep folder")
    files = _names(section, stop="`results.csv`'s columns")
    assert sorted(p.name + ("/" if p.is_dir() else "") for p in out.iterdir()) == sorted(files)
    run = next((out / sw.RUNS).iterdir())
    assert (run / "runner.log").is_file() and (run / "metrics.json").is_file()
    columns = _names(section[section.index("`results.csv`'s columns") :])
    header = sw.read_header(out / sw.RESULTS)
    assert [c for c in header if c != "control.c2"] == columns
