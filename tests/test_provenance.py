"""provenance.json and `zenform --version` (zenform/outputs/provenance.py)."""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import pytest
import tomli_w

from launch.cli import main
from tests.conftest import ROOT, small_raw
from zenform.outputs.provenance import (
    ENVIRONMENT,
    PACKAGES,
    PROVENANCE,
    installed_versions,
    provenance,
    source_revision,
)
from zenform.transport.zenoh_bus import free_tcp_port

needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def _scenario(tmp_path: Path) -> Path:
    f = tmp_path / "s.toml"
    f.write_text(tomli_w.dumps(small_raw(n=2, duration=0.5, dt=0.05)))
    return f


def test_installed_versions_are_importlib_metadatas() -> None:
    names = ("zenform", *PACKAGES)
    assert installed_versions(names) == {n: metadata.version(n) for n in names}
    assert installed_versions(["no-such-distribution-here"]) == {"no-such-distribution-here": None}


def test_installed_versions_compare_names_as_pep_503_and_take_the_first_on_the_path(
    tmp_path: Path,
) -> None:
    first, second = tmp_path / "a", tmp_path / "b"
    for where, version in ((first, "1.2"), (second, "9.9")):
        (where / f"Foo_Bar-{version}.dist-info").mkdir(parents=True)
    (second / "other-3.0.dist-info").mkdir()
    path = [str(tmp_path / "missing"), str(first), str(second)]
    got = installed_versions(["foo.bar", "Other", "absent"], path=path)
    assert got == {"foo.bar": "1.2", "Other": "3.0", "absent": None}


def _git(repo: Path, *args: str) -> str:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GIT_")}
    env |= {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t"}
    env |= {"GIT_COMMITTER_EMAIL": "t@t"}
    return subprocess.run(
        ["git", "-C", str(repo), *args], capture_output=True, text=True, check=True, env=env
    ).stdout.strip()


@needs_git
def test_source_revision_names_the_commit_and_whether_tracked_files_changed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "law.py").write_text("x = 1\n")
    _git(repo, "add", "law.py")
    _git(repo, "commit", "-q", "-m", "one")
    head = _git(repo, "rev-parse", "HEAD")
    assert source_revision(repo) == {"commit": head, "modified": False}
    (repo / "notes.txt").write_text("untracked\n")  # not part of the source
    assert source_revision(repo) == {"commit": head, "modified": False}
    (repo / "law.py").write_text("x = 2\n")
    assert source_revision(repo) == {"commit": head, "modified": True}
    # a GIT_DIR of the user's does not turn it to another repository
    monkeypatch.setenv("GIT_DIR", str(tmp_path / "elsewhere"))
    assert source_revision(repo) == {"commit": head, "modified": True}
    assert source_revision(tmp_path / "not-a-checkout") is None


def test_provenance_says_what_ran_where_and_when() -> None:
    env = {"RUST_BACKTRACE": "1", "ZENOH_RUNTIME": "(app: (worker_threads: 1))", "HOME": "/h"}
    now = datetime.datetime(2026, 12, 24, 11, 0, 5, 123, tzinfo=datetime.UTC)
    p = provenance(["zenform", "simulate", "s.toml"], environ=env, now=now)
    assert p["command"] == ["zenform", "simulate", "s.toml"]
    assert p["environment"] == {k: env[k] for k in ("RUST_BACKTRACE", "ZENOH_RUNTIME")}
    assert p["started_utc"] == "2026-12-24T11:00:05+00:00"
    assert p["zenform"] == metadata.version("zenform")
    assert p["packages"] == {n: metadata.version(n) for n in PACKAGES}
    assert p["python"] == platform.python_version()
    assert p["cwd"] == os.getcwd()
    assert p["cpus"] == len(os.sched_getaffinity(0))
    json.dumps(p)  # all of it JSON


def test_the_readme_names_what_provenance_records() -> None:
    text = " ".join((ROOT / "README.md").read_text().split())
    start = text.index("`provenance.json`: what made it")
    said = text[start : text.index("A distributed run adds", start)]
    for name in PACKAGES:
        assert name in said, name
    for var in ENVIRONMENT:
        assert var in said or ("BLAS" in said and var.endswith("_NUM_THREADS")), var


def test_version_flag_prints_the_version_on_stdout(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"zenform {metadata.version('zenform')}"), out
    assert f"Python {platform.python_version()}" in out
    assert f"numpy {metadata.version('numpy')}" in out
    src = source_revision()
    if src is not None:
        assert f"git {src['commit'][:12]}" in out


def test_simulate_and_an_in_memory_run_write_it(tmp_path: Path) -> None:
    f = _scenario(tmp_path)
    for args in (
        ["simulate", str(f), "--out", str(tmp_path / "sim"), "--no-report"],
        ["run", str(f), "--out", str(tmp_path / "run"), "--transport", "memory", "--no-report"],
    ):
        args += ["--no-rerun", "--quiet"] if args[0] == "run" else []
        assert main(args) == 0
        p = json.loads((Path(args[args.index("--out") + 1]) / PROVENANCE).read_text())
        assert p["command"] == ["zenform", *args]
        assert p["source"] == source_revision()


def test_worldsim_alone_writes_it_where_no_launcher_did(tmp_path: Path) -> None:
    """A hand-made deployment (docker compose): worldsim is the one process
    that knows the result folder. It writes provenance.json before waiting for
    anyone, with its own command line, in place of an earlier run's (compose
    reuses its volume, and passes --force); under a launcher it leaves the
    launcher's (test_runtime)."""
    f, out = _scenario(tmp_path), tmp_path / "out"
    (out / "record").mkdir(parents=True)
    (out / PROVENANCE).write_text('{"command": ["an earlier run"]}')  # compose reuses /data
    stale = out / "record" / "chunk-000099.npz"  # a longer earlier run's last chunk
    stale.write_bytes(b"earlier")
    argv = [sys.executable, "-m", "worldsim", str(f), "--out", str(out), "--force"]
    argv += ["--mode", "peer"]
    argv += ["--listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--no-multicast-scouting"]
    argv += ["--start-timeout", "30", "--no-report"]
    proc = subprocess.Popen(
        argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 60

        def fresh() -> bool:  # --force cleared the earlier one, and worldsim wrote its own
            with contextlib.suppress(FileNotFoundError):
                return "an earlier run" not in (out / PROVENANCE).read_text()
            return False

        while not fresh() and proc.poll() is None:
            assert time.monotonic() < deadline, "no provenance.json within 60 s"
            time.sleep(0.05)
        written = fresh()
        p = json.loads((out / PROVENANCE).read_text()) if written else {}
    finally:
        with contextlib.suppress(ProcessLookupError):  # it may have ended by itself
            os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=10)
    assert written, f"worldsim exited without it:\n{err.decode()[-2000:]}"
    assert p["command"] == [sys.executable, *argv[1:]]
    assert not stale.exists(), "an earlier run's chunk was left to pass for this run's"


def test_worldsim_alone_refuses_an_earlier_run_without_force(tmp_path: Path) -> None:
    """By hand, worldsim owns its folder as `zenform run` does: an earlier run's
    results are refused, named, and left as they were."""
    f, out = _scenario(tmp_path), tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text("{}")
    argv = [sys.executable, "-m", "worldsim", str(f), "--out", str(out), "--mode", "peer"]
    argv += ["--listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--no-multicast-scouting"]
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr  # a usage error, as for any bad flag
    assert "folder is not empty (holds metrics.json" in proc.stderr
    assert "--force" in proc.stderr and "Traceback" not in proc.stderr
    assert sorted(q.name for q in out.iterdir()) == ["metrics.json"]
