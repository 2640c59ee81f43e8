"""provenance.json: what made a result folder, so that a figure can be traced back.

A result is only as good as knowing what produced it. Beside a run's
scenario.toml (what was run) this file says with what and how: zenform's
version and, from a source checkout, its git commit and whether tracked files
differed from it; the versions of the packages the results depend on; Python,
the platform, the host and its CPUs; the environment variables that change
what is measured (RUST_BACKTRACE=1, which this machine's environment sets and
users' usually do not: docs/performance.md, "RUST_BACKTRACE"); the command
line, the working folder and when it started (UTC). `zenform simulate` and
`zenform run` write it (worldsim too, where no launcher started it: a
hand-made deployment, docker compose); `zenform report` leaves it as the run
wrote it. README, "Layout", lists its fields.
"""

from __future__ import annotations

import datetime
import os
import platform
import re
import shutil
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

PROVENANCE = "provenance.json"
# set by the launcher for the worldsim it starts: the folder's provenance.json is
# the launcher's (its command); a worldsim started by hand or by docker compose,
# whose folder may hold an earlier run's, writes its own
PROVENANCE_WRITTEN_ENV = "ZENFORM_PROVENANCE_WRITTEN"
SCHEMA = 1  # provenance.json's "schema": raised when a field changes meaning

# what the results depend on, by distribution name (pyproject's dependencies)
PACKAGES = ("eclipse-zenoh", "numpy", "msgpack", "scipy", "matplotlib", "rerun-sdk", "rich")
# variables that change what a run measures: Rust's backtraces and log, Zenoh's
# runtime threads, BLAS threads (launch/blas.py); their values as set, or absent
ENVIRONMENT = (
    "RUST_BACKTRACE",
    "RUST_LOG",
    "ZENOH_RUNTIME",
    "OPENBLAS_NUM_THREADS",
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "GOTO_NUM_THREADS",
)
# where a source checkout keeps the package: zenform/outputs/ → the repository
SOURCE_ROOT = Path(__file__).resolve().parents[2]
GIT_TIMEOUT = 10.0  # s: a wedged git (a network file system) must not hold a run


def _normalized(name: str) -> str:
    """A distribution's name as PEP 503 compares names."""
    return re.sub(r"[-_.]+", "-", name).lower()


def installed_versions(
    names: Sequence[str], path: Sequence[str] | None = None
) -> dict[str, str | None]:
    """Each distribution's installed version (None: not installed), from the
    `NAME-VERSION.dist-info` folders on `path` (sys.path), the first one found
    winning as in importlib.metadata, whose own import takes 50 ms of a
    command's CPU here."""
    want = {_normalized(n): n for n in names}
    found: dict[str, str] = {}
    for entry in sys.path if path is None else path:
        try:
            items = os.listdir(entry or ".")
        except OSError:  # a zip, a missing folder
            continue
        for item in items:
            if item.endswith(".dist-info"):
                name, _, version = item[: -len(".dist-info")].rpartition("-")
                key = want.get(_normalized(name))
                if key is not None and key not in found:
                    found[key] = version
    return {n: found.get(n) for n in names}


def source_revision(root: Path = SOURCE_ROOT) -> dict[str, Any] | None:
    """The git commit of a source checkout at `root` and whether tracked files
    differ from it ("modified"); None for an installed wheel, without git, or
    where git cannot say (not a repository, another user's, a timeout)."""
    git = shutil.which("git")
    if git is None or not (root / ".git").exists():  # .git is a file in a worktree
        return None
    # the user's GIT_DIR or GIT_WORK_TREE would point git at another repository
    env = {k: v for k, v in os.environ.items() if not k.startswith("GIT_")}

    def ask(*args: str) -> str:
        return subprocess.run(
            [git, "-C", str(root), *args],
            capture_output=True,
            text=True,
            timeout=GIT_TIMEOUT,
            check=True,
            env=env,
        ).stdout

    try:
        commit = ask("rev-parse", "HEAD").strip()
        changed = ask("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "modified": bool(changed.strip())}


def version_line() -> str:
    """`zenform --version`: zenform's version, its source commit, and what it runs on."""
    src = source_revision()
    where = ""
    if src is not None:
        where = f" (git {src['commit'][:12]}{', modified' if src['modified'] else ''})"
    v = installed_versions(("zenform", "eclipse-zenoh", "numpy"))
    parts = [f"zenform {v['zenform'] or '(not installed)'}{where}"]
    parts.append(f"Python {platform.python_version()}")
    parts += [f"{p} {v[p]}" for p in ("eclipse-zenoh", "numpy") if v[p]]
    return " · ".join(parts)


def provenance(
    command: Sequence[str],
    *,
    environ: Mapping[str, str] | None = None,
    now: datetime.datetime | None = None,
) -> dict[str, Any]:
    """provenance.json's content for `command` (its whole command line, e.g.
    ["zenform", "simulate", ...]) started `now`."""
    env = os.environ if environ is None else environ
    started = now or datetime.datetime.now(datetime.UTC)
    versions = installed_versions(("zenform", *PACKAGES))
    return {
        "schema": SCHEMA,
        "zenform": versions.pop("zenform"),
        "source": source_revision(),
        "packages": versions,
        "python": platform.python_version(),
        "executable": sys.executable,
        "platform": platform.platform(),
        "host": platform.node(),
        # the CPUs this command may use (its affinity), which may be fewer than the host's
        "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "environment": {k: env[k] for k in ENVIRONMENT if k in env},
        "command": list(command),
        "cwd": os.getcwd(),
        "started_utc": started.isoformat(timespec="seconds"),
    }


def write_provenance(out: Path, command: Sequence[str]) -> Path:
    """out/provenance.json for `command` (written whole or not at all); returns its path."""
    from zenform.outputs.results import write_json  # numpy and the law: only when writing

    path = out / PROVENANCE
    write_json(path, provenance(command))
    return path
