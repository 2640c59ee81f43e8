"""report.png drawn by worker processes forked before the run.

`zenform simulate` spent as long drawing its report as simulating
(docs/performance.md): matplotlib's import, the figure's frame, then one draw
of twelve panels whose cost is their ticks and text. One worker, forked first of
all, imports matplotlib on the other core while the parent reads the scenario,
builds the scenario's part of the figure (`Report(sc)`) once it is told it
(`ReportWorkers.begin`) while the loop runs, then forks one copy of itself per
further band of rows (the frame is built once), and each lays its band's frame
out once, unpainted, so that its text is measured by the time the data comes.
The workers run WORKER_NICE below the parent and, until the loop ends, off one
of the CPUs it may use (`loop_cpus`): until then their work is ahead of need,
and the loop's time is the command's. When another program keeps a core busy,
the scheduler then no longer puts a worker beside the loop (docs/performance.md,
"three changes around the command"; with nothing else running it leaves the
loop a core anyway). After the loop each draws its rows of panels while the
parent computes the metrics, all but what the metrics bring (the text cell,
the suptitle), which it paints over them once they come; it then
deflates the chunks of report.png's stream that its painted rows fill
(zenform/outputs/png.py); the parent deflates the few other chunks (the
white margins, the rows where one band ends and the next begins) and joins
the pieces into the file.
Given the number of samples, the workers share the run's trajectory with the
parent (`ReportWorkers.shared`, in a memfd made before the fork, which `begin`
sizes and both map; the loop writes into it): after the loop they are told so,
and no byte of it is piped. Where there is no memfd it is piped.

Where the bands' ink does not meet (no artist of one band reaches into the
pixel rows of another) the joined image is the one-pass image pixel for pixel,
since each pixel was painted by the artists of one band only, on the same white
face, and its file is the one-pass file byte for byte, since each chunk is
deflated on its own whoever deflates it. Where it would meet, or a worker
fails, this process draws the report (`write_report`) and says why through
`warn`: report.png is the same whichever way it was made (tests/test_drawing.py).

POSIX only (os.fork); `ReportWorkers.start` returns None where it is missing,
on one core, and in a process that has imported matplotlib already.
"""

from __future__ import annotations

import contextlib
import gc
import mmap
import os
import pickle
import select
import signal
import struct
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple, NoReturn

import numpy as np

from zenform.config.scenario import Scenario
from zenform.law.simulate import Trajectory
from zenform.outputs.png import (
    PNG_LEVEL,
    Piece,
    chunks,
    deflate_piece,
    opaque,
    png_from_pieces,
    write_atomic,
)

# The panel rows each worker draws (of the report's 4, or 6 with latency), top
# to bottom; each row is three axes. Row 0 carries the suptitle. Measured on
# the paper's report: rows 0-1 draw in about the time of rows 2-3 (their text
# cell and 105 distance lines).
BANDS = {4: ((0, 1), (2, 3)), 6: ((0, 1), (2, 3, 4, 5))}

_LEN = struct.Struct("<Q")
# How long the parent waits on a worker's pipe before drawing the report itself
# (a band takes under a second on the paper's report; a stopped or wedged
# worker must not hang the command).
PATIENCE = 60.0
_WHITE = 255  # the figure's face: every channel of an unpainted pixel
WORKER_NICE = 5  # the workers' niceness above the parent's


def loop_cpus() -> tuple[frozenset[int], frozenset[int]] | None:
    """The CPUs this process may use, and those the workers keep to while the
    loop runs (all but the lowest, which the scheduler then gives the loop);
    None where affinity is not Linux's or there is one CPU to use."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    cpus = frozenset(os.sched_getaffinity(0))
    return (cpus, cpus - {min(cpus)}) if len(cpus) > 1 else None


def _keep_to(cpus: frozenset[int] | None, pid: int = 0) -> None:
    # one thread's set (pid: a process's first thread): a worker starts no
    # thread before it takes the set back, bar BLAS's with a user's thread count
    if cpus:
        # gone already, or a CPU set taken away meanwhile (cgroups): as it is
        with contextlib.suppress(OSError):
            os.sched_setaffinity(pid, cpus)


def _children(pid: int) -> list[int]:
    """The pids of a process's children (Linux's /proc; [] where it is missing)."""
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(p) for p in f.read().split()]
    except (OSError, ValueError):
        return []


class WorkerError(RuntimeError):
    """A report worker failed or could not hand over its band."""


def _ready(fd: int, event: int, deadline: float | None) -> None:
    """Wait until fd is ready for `event` (select.POLLIN / POLLOUT); a deadline
    (time.monotonic) passed raises WorkerError: a worker that hangs is given up."""
    if deadline is None:
        return
    poller = select.poll()
    poller.register(fd, event)
    left = deadline - time.monotonic()
    if left <= 0 or not poller.poll(left * 1000.0):
        raise WorkerError("no answer in time (a stopped or wedged worker)")


def _write_all(fd: int, data: bytes | memoryview, deadline: float | None) -> None:
    view = memoryview(data).cast("B")
    while view:
        _ready(fd, select.POLLOUT, deadline)
        try:
            view = view[os.write(fd, view) :]
        except BlockingIOError:  # a non-blocking pipe with no room for any of it now
            if deadline is None:
                select.select([], [fd], [])


def _read_exactly(fd: int, n: int, deadline: float | None) -> bytearray:
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        _ready(fd, select.POLLIN, deadline)
        k = os.readv(fd, [view[got:]])
        if k == 0:
            raise WorkerError(f"pipe closed after {got} of {n} bytes")
        got += k
    return buf


def send(fd: int, obj: Any, deadline: float | None = None) -> None:
    """obj pickled with its arrays' memory written as it is (pickle 5, out of band)."""
    buffers: list[pickle.PickleBuffer] = []
    head = pickle.dumps(obj, protocol=5, buffer_callback=buffers.append)
    raws = [b.raw() for b in buffers]
    sizes = _LEN.pack(len(raws)) + b"".join(_LEN.pack(r.nbytes) for r in raws)
    _write_all(fd, sizes + _LEN.pack(len(head)), deadline)
    _write_all(fd, head, deadline)
    for r in raws:
        _write_all(fd, r, deadline)


def receive(fd: int, deadline: float | None = None) -> Any:
    """What `send` wrote on the other end of the pipe (by `deadline`, if given)."""
    (count,) = _LEN.unpack(_read_exactly(fd, _LEN.size, deadline))
    raw = _read_exactly(fd, _LEN.size * (count + 1), deadline)
    *sizes, n_head = struct.unpack(f"<{count + 1}Q", raw)
    head = _read_exactly(fd, n_head, deadline)
    return pickle.loads(head, buffers=[_read_exactly(fd, s, deadline) for s in sizes])


def panels_of(rows: Sequence[int]) -> frozenset[int]:
    """The Report axes indices of these panel rows (three per row)."""
    return frozenset(3 * r + c for r in rows for c in range(3))


def ink_rows(rgba: np.ndarray) -> tuple[int, int] | None:
    """First and last pixel row holding anything but the white face; None if blank."""
    painted = np.flatnonzero((rgba[..., :3] != _WHITE).any(axis=(1, 2)))
    return None if painted.size == 0 else (int(painted[0]), int(painted[-1]))


class BandImage(NamedTuple):
    """A band's painted rows, as a worker hands them over: deflated where they
    fill a chunk of report.png's stream (zenform/outputs/png.py), else as pixels."""

    top: int  # its first painted row
    stop: int  # the row after its last painted one
    pieces: dict[int, Piece]  # chunk index: its piece, for the chunks wholly within
    loose: list[tuple[int, np.ndarray]]  # (first row, RGB rows): its rows in no such chunk


def band_image(rgba: np.ndarray, level: int = PNG_LEVEL) -> BandImage | None:
    """The band a worker drew (the whole figure's (H, W, 4) pixels, painted in its
    rows only), its chunks deflated here; None where it painted nothing.

    Raises WorkerError for a band with transparent pixels: report.png is then
    RGBA, which one process writes from the whole image.
    """
    ink = ink_rows(rgba)
    if ink is None:
        return None
    if not opaque(rgba):
        raise WorkerError("the band has transparent pixels")
    h, px = rgba.shape[0], rgba[..., :3]
    top, stop = ink[0], ink[1] + 1
    inside = [(k, a, b) for k, (a, b) in enumerate(chunks(h)) if a >= top and b <= stop]
    pieces = {k: deflate_piece(px[a:b], b == h, level) for k, a, b in inside}
    first, last = (inside[0][1], inside[-1][2]) if inside else (stop, stop)
    loose = [(r, np.ascontiguousarray(px[r:z])) for r, z in ((top, first), (last, stop)) if r < z]
    return BandImage(top, stop, pieces, loose)


def join_bands(
    shape: Sequence[int], bands: Sequence[BandImage | None], level: int = PNG_LEVEL
) -> list[Piece]:
    """report.png's pieces from bands of the same figure, top to bottom, on the
    white face: theirs where a band deflated a chunk, the others deflated here.

    Raises WorkerError where one band's ink reaches into the next one's rows
    (the image would differ from the one-pass image there), or a band is blank.
    """
    h, w = shape[0], shape[1]
    done: list[BandImage] = []
    for i, band in enumerate(bands):
        if band is None:
            raise WorkerError(f"band {i} is blank")
        if done and band.top < done[-1].stop:
            last = done[-1].stop - 1
            raise WorkerError(f"band {i - 1} paints down to row {last}, band {i} from {band.top}")
        done.append(band)
    pieces = []
    for k, (a, z) in enumerate(chunks(h)):
        piece = next((b.pieces[k] for b in done if k in b.pieces), None)
        if piece is None:  # rows of no band, or of two, or a band's first or last
            px = np.full((z - a, w, 3), _WHITE, dtype=np.uint8)
            for b in done:
                for r, rows in b.loose:
                    lo, hi = max(a, r), min(z, r + len(rows))
                    if lo < hi:
                        px[lo - a : hi - a] = rows[lo - r : hi - r]
            piece = deflate_piece(px, z == h, level)
        pieces.append(piece)
    return pieces


# what `take` sends for a trajectory the workers share already (ReportWorkers.shared)
SHARED = "shared"


def _draw_band(
    report: Any,
    band: Sequence[int],
    rfd: int,
    wfd: int,
    shared: Trajectory | None,
    cpus: frozenset[int] | None = None,
) -> None:
    """One band: (trajectory, or SHARED), (metrics, latency) in; its painted rows
    out. `cpus`: those to use once the trajectory has come (the loop is over)."""
    from zenform.outputs.report import SOFTWARE

    only = panels_of(band)
    # While the loop still runs: lay out the band's frame once without painting
    # it. Its titles, labels, legends and time ticks are then measured when the
    # data comes (matplotlib caches text layouts), a sixth of a band's drawing.
    report.show_only(only)
    report.fig.draw_without_rendering()
    tr = receive(rfd)
    # the loop is over: every CPU the parent may use (ReportWorkers.take has
    # set it already where Linux's /proc lists the lead's copies)
    _keep_to(cpus)
    if tr is None:  # the report is not wanted after all
        return
    if isinstance(tr, str) and tr == SHARED and shared is not None:
        tr = shared  # the parent's loop wrote it where this process sees it
    report.add_trajectory(tr, only=only)
    late = paint_ahead(report, only)  # while the parent computes the metrics
    metrics, latency = receive(rfd)
    report.add_metrics(metrics, latency, only=only)
    paint_rest(report, only, late)
    rgba = np.asarray(report.fig.canvas.buffer_rgba())
    # deflated here, beside the other bands: the parent only joins the pieces
    send(wfd, ("ok", rgba.shape, band_image(rgba), report.fig.dpi, SOFTWARE))


def paint_ahead(report: Any, only: frozenset[int]) -> list[int]:
    """Paint the band's panels the metrics do not change (they are computed
    meanwhile); returns the axes left for paint_rest. What the metrics bring,
    the text cell, the latency rows and the suptitle, is painted over it after
    in the order of one pass: those axes come last among the figure's, and the
    suptitle after every axes (tests/test_drawing.py: the same pixels)."""
    late = sorted(only & report.METRICS_AXES)
    for i in late:
        report.axes[i].set_visible(False)
    report.fig.canvas.draw()
    return late


def paint_rest(report: Any, only: frozenset[int], late: Sequence[int]) -> None:
    """After add_metrics: paint the axes paint_ahead left, then the suptitle."""
    report.show_only(only)
    for i in late:
        report.fig.draw_artist(report.axes[i])
    suptitle = report.fig._suptitle  # None until add_metrics(…, only ∋ 0)
    if suptitle is not None and suptitle.get_visible():
        report.fig.draw_artist(suptitle)


def _shared_trajectory(
    memory: int, sc: Scenario, samples: int, access: int = mmap.ACCESS_WRITE
) -> Trajectory | None:
    """The trajectory of `samples` samples the parent's loop writes into `memory`
    (a memfd both map, the first bytes of the file ReportWorkers.begin wrote);
    None for none. The workers map it read-only (`access`): what they do can
    never change the trajectory the parent saves."""
    if samples <= 0:
        return None
    n = sc.n_robots
    buffer = mmap.mmap(memory, Trajectory.nbytes(samples, n), access=access)
    return Trajectory.in_buffer(samples, n, buffer)


def _read_scenario(memory: int, offset: int, length: int) -> Scenario:
    """The scenario ReportWorkers.begin pickled into the file at `offset`."""
    data = bytearray()
    while len(data) < length:
        got = os.pread(memory, length - len(data), offset + len(data))
        if not got:
            raise WorkerError(f"the scenario's {length} bytes end after {len(data)}")
        data += got
    sc = pickle.loads(data)
    if not isinstance(sc, Scenario):
        raise WorkerError(f"expected a scenario, got {type(sc).__name__}")
    return sc


def _serve(
    rows: int,
    pipes: Sequence[tuple[int, int]],
    memory: int,
    cpus: frozenset[int] | None = None,
) -> NoReturn:
    """The lead worker: matplotlib imported, then the scenario awaited (on the
    first band's pipe: where ReportWorkers.begin wrote it into `memory`, or
    EOF if it never will), the frame built once, then a forked copy per
    further band; each draws its band (pipes[i]: its input and output fds), on
    `cpus` once the trajectory has come. `memory`: also the file the parent's
    loop writes its samples into, where they are shared."""
    status, mine, kids = 1, 0, []
    # no cyclic collection in a worker: it lives for one report, whose cycles
    # (figure, axes, transforms) hold a megabyte or so in all, while the ~250
    # collections the figure's objects set off cost 5 % of its frame's CPU
    # (docs/performance.md, "the report's frame, lighter")
    gc.disable()
    try:
        # imported while the parent reads the scenario (ReportWorkers.start)
        from zenform.outputs.report import Report

        try:
            samples, offset, length = receive(pipes[0][0])
            begun = True
        except WorkerError:  # closed unbegun: the run stopped first (a refused scenario)
            begun = False
        if begun:
            sc = _read_scenario(memory, offset, length)
            shared = _shared_trajectory(memory, sc, samples, mmap.ACCESS_READ)
            os.close(memory)  # (mmap keeps a duplicate of its own while it lives)
            # no text is measured or drawn before the copies fork: the fonts
            # FreeType opens would be shared with them (see ReportWorkers.start)
            report = Report(sc, rows=rows)
            for i in range(1, len(pipes)):
                pid = os.fork()
                if pid == 0:
                    mine, kids = i, []
                    break
                kids.append(pid)
            for j, fds in enumerate(pipes):
                if j != mine:  # only its own pipe stays open: EOF reaches the others
                    for fd in fds:
                        os.close(fd)
            _draw_band(report, BANDS[rows][mine], *pipes[mine], shared, cpus)
        status = 0
    except BaseException as exc:  # told to the parent, which draws the report itself
        with contextlib.suppress(BaseException):  # else the parent has gone: none to tell
            send(pipes[mine][1], ("error", f"{type(exc).__name__}: {exc}"))
    finally:
        for fd in pipes[mine]:  # a parent still writing to it gets EPIPE, not a wait
            with contextlib.suppress(OSError):
                os.close(fd)
        for pid in kids:  # the lead reaps its copies (the parent kills the group)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
        os._exit(status)  # never the parent's atexit handlers, buffers or finalizers


def _memory_file() -> tuple[int, bool]:
    """An empty file to hand the workers the scenario through, by descriptor (a
    forked worker inherits it; ReportWorkers.begin writes it once it is read),
    and whether it may hold the shared trajectory too: Linux's memfd (memory),
    else an unlinked temporary file, written only (a mapping of a file on a
    full disk would kill the loop with SIGBUS: the trajectory is piped there)."""
    if hasattr(os, "memfd_create"):
        return os.memfd_create("zenform-report"), True
    import tempfile

    fd, name = tempfile.mkstemp(prefix="zenform-report-")
    os.unlink(name)
    return fd, False


class ReportWorkers:
    """Workers drawing one report in bands (`BANDS[rows]`), one process group
    led by the worker the parent forked.

    Fork them first of all (`start()`: the lead imports matplotlib while the
    parent reads the scenario), tell them the scenario before the run
    (`begin`), hand them the trajectory as soon as it exists (`take`) and the
    metrics (`finish`), then `draw(path)` writes report.png. `close()` reaps
    them, killing what does not exit by itself: no worker outlives it. The
    parent waits at most PATIENCE s at a hand-over before drawing the report
    itself, and once it has given up on them, at none after.
    """

    def __init__(self, rows: int = 4, patience: float = PATIENCE) -> None:
        self.sc: Scenario | None = None
        self.rows = rows
        self.patience = patience
        # the run's trajectory in memory the workers share, where `begin` asks
        # for it; the loop writes into it (simulate's `out`), and `take` then
        # sends them none of its bytes
        self.shared: Trajectory | None = None
        self._memory: int | None = None  # the scenario's file (and `shared`'s), until begin
        self._sharable = False  # whether `shared` may live in it (_memory_file)
        self._drawn = False  # every band came: the workers exit by themselves
        self._pid: int | None = None
        self._fds: list[tuple[int, int]] = []  # per band: to it, from it
        self._taken: Trajectory | None = None
        self._finished: tuple[Mapping[str, Any] | None, Mapping[str, Any] | None] | None = None
        self._failed: BaseException | None = None
        # (all, the workers' while the loop runs): see loop_cpus
        cpus = loop_cpus()
        self._narrowed = cpus is not None  # take() widens the workers again
        sys.stdout.flush()  # a forked child must not write the parent's buffers again
        sys.stderr.flush()
        theirs: list[tuple[int, int]] = []
        try:
            self._memory, self._sharable = _memory_file()
            for _ in BANDS[rows]:
                to_r, to_w = os.pipe()
                from_r, from_w = os.pipe()
                theirs.append((to_r, from_w))
                self._fds.append((to_w, from_r))
                # a blocking write waits for all its bytes to fit, deadline or
                # not: a worker that stops reading (stopped, or still importing
                # while the scenario and a piped trajectory fill its pipe) must
                # cost the parent no more than its patience
                os.set_blocking(to_w, False)
            pid = os.fork()
            if pid == 0:  # the lead worker: whatever happens, it never returns from here
                try:
                    # Ctrl-C is the parent's to handle: it closes the workers
                    signal.signal(signal.SIGINT, signal.SIG_IGN)
                    os.setpgid(0, 0)  # close() kills the lead and its copies together
                    # the loop comes first while it runs: what the workers do
                    # then is ahead of need; after it the parent only waits
                    with contextlib.suppress(OSError):
                        os.nice(WORKER_NICE)
                    for fds in self._fds:
                        for fd in fds:
                            os.close(fd)
                    _serve(rows, theirs, self._memory, None if cpus is None else cpus[0])
                finally:
                    os._exit(1)
            self._pid = pid
            # as the child does, whichever runs first: both calls succeed
            with contextlib.suppress(PermissionError, ProcessLookupError):
                os.setpgid(pid, pid)
            # set here, not by the child: take() widens it again, whenever the
            # child runs (its copies inherit it)
            _keep_to(None if cpus is None else cpus[1], pid)
        except BaseException:
            self.close()
            raise
        finally:
            for fds in theirs:
                for fd in fds:
                    os.close(fd)

    @classmethod
    def start(
        cls,
        sc: Scenario | None = None,
        rows: int = 4,
        patience: float = PATIENCE,
        samples: int = 0,
    ) -> ReportWorkers | None:
        """Workers for a report, or None where they cannot help; with `sc`,
        begun at once (`begin(sc, samples)`)."""
        if not hasattr(os, "fork") or (os.cpu_count() or 1) < 2:
            return None  # one core: a worker would only take turns with the loop
        if "matplotlib" in sys.modules:
            # a process that has drawn may hold fonts open (FreeType reads them
            # through file offsets the forked workers would share: glyphs read
            # amiss, seen as FT_Load_Glyph errors); it also gains no import
            return None
        try:
            workers = cls(rows, patience)
        except OSError:  # no memfd, pipe or fork to be had (a sandbox, EMFILE): one process
            return None
        if sc is not None:
            workers.begin(sc, samples)
        return workers

    def begin(self, sc: Scenario, samples: int = 0) -> None:
        """The report is of `sc`: the lead builds its frame now. samples > 0:
        with `shared`, a trajectory of that many samples to run into (where
        the file allows: else take() pipes the trajectory)."""
        if self.sc is not None or self._memory is None:
            raise ValueError("begin() was called already, or the workers are closed")
        self.sc = sc
        memory = self._memory
        try:
            # the scenario after the trajectory's bytes, in the file: a pipe
            # holds 64 kB, which a large scenario exceeds, and the lead reads
            # it only once matplotlib is imported (this process must not wait)
            if not self._sharable:
                samples = 0
            offset = Trajectory.nbytes(samples, sc.n_robots) if samples > 0 else 0
            data = pickle.dumps(sc, protocol=pickle.HIGHEST_PROTOCOL)
            os.ftruncate(memory, offset + len(data))
            view = memoryview(data)
            while view:
                view = view[os.pwrite(memory, view, offset + len(data) - len(view)) :]
            self.shared = _shared_trajectory(memory, sc, samples)
            send(self._fds[0][0], (samples, offset, len(data)), time.monotonic() + self.patience)
        except Exception as exc:  # a dead worker, a full disk, a scenario that would not pickle
            # draw() says it and draws in one process
            failed = isinstance(exc, (OSError, WorkerError))
            self._failed = exc if failed else WorkerError(f"{type(exc).__name__}: {exc}")
        finally:
            os.close(memory)
            self._memory = None

    def take(self, tr: Trajectory) -> None:
        """Hand every band's worker the trajectory (they draw its panels meanwhile)."""
        if self.sc is None:
            raise ValueError("begin(sc) first")
        if self._taken is not None:
            raise ValueError("take() was called already")
        self._taken = tr
        if self._failed is not None:  # given up on already: not waited for again
            return
        if self._narrowed and self._pid is not None:
            # the loop is over: the lead, then the copies it has forked, on
            # every CPU this process may use now (`taskset -p` may have changed
            # them meanwhile; a copy forked after the first call inherits them)
            cpus = frozenset(os.sched_getaffinity(0))
            _keep_to(cpus, self._pid)
            for pid in _children(self._pid):
                _keep_to(cpus, pid)
        deadline = time.monotonic() + self.patience
        what: Trajectory | str = SHARED if tr is self.shared else tr
        for to_w, _ in self._fds:
            try:
                send(to_w, what, deadline)
            except (OSError, WorkerError) as exc:  # a dead or wedged worker: draw() falls back
                self._failed = exc
                return

    def finish(self, metrics: Mapping[str, Any] | None, latency: Mapping[str, Any] | None) -> None:
        """Hand every worker the metrics (and a run's latency.json): they draw now."""
        tr, sc = self._taken, self.sc
        if tr is None or sc is None:
            raise ValueError("take(tr) first")
        self._finished = (metrics, latency)
        if self._failed is not None:  # given up on already: not waited for again
            return
        try:
            if latency:  # a distributed run's report (not simulate's: matplotlib is no cost then)
                from zenform.outputs.report import LATENCY_ROWS

                rows = LATENCY_ROWS
            else:
                rows = 4
            if rows != self.rows or tr.pose.shape[0] == 0 or tr.pose.shape[1] != sc.n_robots:
                raise WorkerError(f"started for {self.rows} rows of {sc.n_robots} robots")
            deadline = time.monotonic() + self.patience
            for to_w, _ in self._fds:
                send(to_w, (metrics, latency), deadline)
        except (WorkerError, OSError) as exc:
            self._failed = exc  # draw() tells it and draws here

    def draw(self, path: str | Path, warn: Callable[[str], None] = print) -> Path:
        """report.png at `path` from the workers' bands, or drawn here if they failed."""
        tr, finished, sc = self._taken, self._finished, self.sc
        if tr is None or finished is None or sc is None:
            raise ValueError("take(tr) and finish(metrics, latency) first")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            if self._failed is not None:
                raise self._failed
            deadline = time.monotonic() + self.patience
            bands = []
            for _, from_r in self._fds:
                reply = receive(from_r, deadline)
                if reply[0] != "ok":
                    raise WorkerError(reply[1])
                bands.append(reply[1:])
            self._drawn = True
            shape, dpi, software = bands[0][0], bands[0][2], bands[0][3]
            pieces = join_bands(shape, [band for _, band, _, _ in bands])
        except (WorkerError, OSError, EOFError, pickle.UnpicklingError) as exc:
            from zenform.outputs.report import write_report

            self.close()  # no copy left drawing on the other core meanwhile
            warn(f"report: drawn in one process (the workers': {exc})")
            return write_report(tr, sc, path, *finished)
        finally:
            self.close()
        return write_atomic(path, png_from_pieces(shape[1], shape[0], 3, pieces, dpi, software))

    def close(self, grace: float = 2.0) -> None:
        """Reap the workers. Once every band has come they exit by themselves
        (the lead after reaping its copies), given `grace` s; before that,
        nothing they would still do is wanted (a refused or failed run, an
        interrupt, a fallback to one process), and they are killed at once."""
        for fds in self._fds:
            for fd in fds:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._fds = []
        if self._memory is not None:  # never begun
            with contextlib.suppress(OSError):
                os.close(self._memory)
            self._memory = None
        if self._pid is None:
            return
        pid, self._pid = self._pid, None
        end = time.monotonic() + (grace if self._drawn else 0.0)
        status: int | None = None
        try:
            while True:
                got, code = os.waitpid(pid, os.WNOHANG)
                if got:
                    status = code
                    break
                if time.monotonic() >= end:
                    break
                time.sleep(0.005)
        except ChildProcessError:
            return  # reaped already
        if status is not None and not os.WIFSIGNALED(status):
            return  # it exited by itself, having reaped its copies
        # still running, or killed (its copies then left): the whole group
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, signal.SIGKILL)
        if status is None:
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
