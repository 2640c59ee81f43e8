"""Crash-safe recording: samples are written in small atomic chunks.

A run records into `DIR/record/chunk-NNNNNN.npz`, each chunk written to a
temporary name and renamed into place, so a process killed at any instant
leaves only whole chunks behind; `load_record` stitches them back together
and `zenform report DIR` rebuilds the results from them. Events (faults,
collisions, drops) go line by line to `DIR/events.jsonl`, flushed per line.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from zenform.law.kinematics import FloatArray
from zenform.law.simulate import Trajectory

CHUNK_GLOB = "chunk-*.npz"


class Recorder:
    """Buffers samples of N robots and writes a chunk every `chunk` samples.

    append() takes t (s), pose, desired (N, 3), v, w (N,), frozen (N,) bool and
    the leader pose (3,); desired may hold NaN where it is not known.
    """

    def __init__(self, out: str | Path, n: int, chunk: int = 200) -> None:
        self.dir = Path(out) / "record"
        self.dir.mkdir(parents=True, exist_ok=True)
        for old in self.dir.glob(CHUNK_GLOB):
            old.unlink()  # a fresh run never mixes with an older one's chunks
        self.n, self.chunk = n, chunk
        self._seq = 0
        self._rows: dict[str, list[Any]] = {f: [] for f in Trajectory.FIELDS}
        self.samples = 0
        self._events = (Path(out) / "events.jsonl").open("w", buffering=1, encoding="utf-8")

    def append(
        self,
        t: float,
        pose: FloatArray,
        desired: FloatArray,
        v: FloatArray,
        w: FloatArray,
        frozen: np.ndarray,
        leader: FloatArray,
    ) -> None:
        if pose.shape != (self.n, 3) or desired.shape != (self.n, 3):
            raise ValueError(
                f"pose/desired must be ({self.n}, 3), got {pose.shape}, {desired.shape}"
            )
        row = {
            "t": float(t),
            "pose": np.array(pose, dtype=np.float64),
            "desired": np.array(desired, dtype=np.float64),
            "v": np.array(v, dtype=np.float64),
            "w": np.array(w, dtype=np.float64),
            "frozen": np.array(frozen, dtype=bool),
            "leader": np.array(leader, dtype=np.float64),
        }
        for f, x in row.items():
            self._rows[f].append(x)
        self.samples += 1
        if len(self._rows["t"]) >= self.chunk:
            self.flush()

    def flush(self) -> None:
        if not self._rows["t"]:
            return
        arrays = {f: np.asarray(x) for f, x in self._rows.items()}
        final = self.dir / f"chunk-{self._seq:06d}.npz"
        tmp = self.dir / f".chunk-{self._seq:06d}.tmp.npz"
        np.savez(tmp, **arrays)
        os.replace(tmp, final)
        self._seq += 1
        self._rows = {f: [] for f in Trajectory.FIELDS}

    def event(self, t: float, kind: str, **data: Any) -> None:
        """One line of events.jsonl: sim time, wall time, kind and details."""
        rec = {"t": round(float(t), 6), "wall": time.time(), "kind": kind, **data}
        self._events.write(json.dumps(rec, default=str) + "\n")

    def close(self) -> None:
        self.flush()
        self._events.close()


def load_record(out: str | Path) -> tuple[Trajectory, int]:
    """Stitch the chunks of DIR/record into a Trajectory; returns it and the number
    of unreadable chunks skipped (0 for a clean run)."""
    parts: list[dict[str, np.ndarray]] = []
    bad = 0
    for f in sorted((Path(out) / "record").glob(CHUNK_GLOB)):
        try:
            with np.load(f) as z:
                parts.append({k: z[k] for k in Trajectory.FIELDS})
        except (OSError, ValueError, KeyError, EOFError):
            bad += 1
    if not parts:
        raise FileNotFoundError(f"{out}: no recorded chunks in record/")
    return Trajectory(**{k: np.concatenate([p[k] for p in parts]) for k in Trajectory.FIELDS}), bad


def read_events(out: str | Path) -> list[dict[str, Any]]:
    """Events of a run; a line cut short by a crash is skipped."""
    path = Path(out) / "events.jsonl"
    if not path.exists():
        return []
    events = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            events.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return events
