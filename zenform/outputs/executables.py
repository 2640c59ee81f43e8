"""Where the rerun executable of this environment is (no rerun import: the
launcher names it in its last line and merges .rrd parts with it)."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path


def rerun_executable() -> str | None:
    """rerun-sdk installs its viewer and CLI beside Python (.venv/bin/rerun), which
    is on PATH only in an activated venv; else the one on PATH; None without one."""
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() else shutil.which("rerun")
