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
import zipfile
import zlib
from dataclasses import dataclass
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


@dataclass(frozen=True)
class RecordGap:
    """Samples lost to unreadable chunks (consecutive ones form one gap).

    chunks: the damaged file names; t0, t1 (s): sim times of the first and
    last missing sample, samples: how many; estimated from the chunk size
    for a gap at the end of the record (nothing after it to measure by),
    None where even that is unknown (no readable chunk).
    """

    chunks: tuple[str, ...]
    t0: float | None
    t1: float | None
    samples: int | None

    def describe(self) -> str:
        n = "an unknown number of" if self.samples is None else str(self.samples)
        span = "" if self.t0 is None else f" (t = {self.t0:.6g} … {self.t1:.6g} s)"
        return f"record: {', '.join(self.chunks)} unreadable: {n} samples missing{span}"


# what numpy's and zipfile's readers raise for a cut or garbled .npz
UNREADABLE = (
    OSError,
    ValueError,
    KeyError,
    EOFError,
    NotImplementedError,
    zlib.error,
    zipfile.BadZipFile,
)


class NoRecordError(FileNotFoundError):
    """A folder with no readable chunk in record/: nothing to rebuild a run from."""


def read_record(out: str | Path) -> tuple[Trajectory, list[RecordGap]]:
    """Stitch the chunks of DIR/record into a Trajectory; returns it and the gaps
    the unreadable chunks leave (none for a clean run)."""
    items: list[tuple[str, dict[str, np.ndarray] | None]] = []
    for f in sorted((Path(out) / "record").glob(CHUNK_GLOB)):
        try:
            with np.load(f) as z:
                part = {k: z[k] for k in Trajectory.FIELDS}
            if part["t"].ndim != 1 or part["t"].size == 0:
                raise ValueError("no samples")
            items.append((f.name, part))
        except UNREADABLE:
            items.append((f.name, None))  # e.g. cut short: a truncated zip
    parts = [p for _, p in items if p is not None]
    if not parts:
        raise NoRecordError(f"{out}: no readable recorded chunks in record/")
    tr = Trajectory(**{k: np.concatenate([p[k] for p in parts]) for k in Trajectory.FIELDS})
    return tr, _gaps(items)


def _gaps(items: list[tuple[str, dict[str, np.ndarray] | None]]) -> list[RecordGap]:
    steps = np.concatenate([np.diff(p["t"]) for _, p in items if p is not None])
    dt = float(np.median(steps)) if steps.size and np.median(steps) > 0 else None
    size = max(p["t"].size for _, p in items if p is not None)  # a whole chunk's samples
    gaps: list[RecordGap] = []
    j = 0
    while j < len(items):
        if items[j][1] is not None:
            j += 1
            continue
        end = j
        while end < len(items) and items[end][1] is None:
            end += 1
        names = tuple(name for name, _ in items[j:end])
        before = items[j - 1][1] if j > 0 else None
        after = items[end][1] if end < len(items) else None
        t_before = float(before["t"][-1]) if before is not None else None
        if dt is None:
            gaps.append(RecordGap(names, None, None, None))
        elif after is not None:
            t_after = float(after["t"][0])
            first = t_before + dt if t_before is not None else 0.0
            n = round((t_after - first) / dt)
            gaps.append(RecordGap(names, first, t_after - dt, n))
        else:  # the end of the record: as many samples as whole chunks hold
            assert t_before is not None  # some chunk is readable, and it comes before
            n = size * len(names)
            gaps.append(RecordGap(names, t_before + dt, t_before + n * dt, n))
        j = end
    return gaps


def load_record(out: str | Path) -> tuple[Trajectory, int]:
    """Stitch the chunks of DIR/record into a Trajectory; returns it and the number
    of unreadable chunks skipped (0 for a clean run). `read_record` says where."""
    tr, gaps = read_record(out)
    return tr, sum(len(g.chunks) for g in gaps)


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
