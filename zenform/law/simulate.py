"""The centralized reference simulator: all robots stepped together.

Time semantics (shared with the distributed runtime): at step k, t = k·dt;
the control is computed from the state at t and held over [t, t+dt); the
sample recorded for step k is the state at t and the command applied from t.
"""

from __future__ import annotations

import dataclasses
import io
import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from zenform.config.network import KINDS, LINK_KIND, LOCKSTEP_EPS, PERFECT, LinkParams
from zenform.config.scenario import Scenario
from zenform.law.control import FreeStep, FreezeState, formation_step
from zenform.law.kinematics import ArcStep, FloatArray, count_nonzero, integrate_unicycle
from zenform.law.reckoning import LawModel, ReferenceSensing

Progress = Callable[[int, int], None]

# bytes per write into trajectory.npz: deflated a piece at a time, never the whole array
_CHUNK = 1 << 20


@dataclass
class Trajectory:
    """Samples of a run (K samples, N robots).

    t (K,) s; pose, desired (K, N, 3) [x, y, θ] where desired is the reference
    the robot tracked (held while frozen); v (K, N) m/s; w (K, N) rad/s;
    frozen (K, N) bool; leader (K, 3) the leader pose.
    """

    t: FloatArray
    pose: FloatArray
    desired: FloatArray
    v: FloatArray
    w: FloatArray
    frozen: np.ndarray
    leader: FloatArray

    FIELDS = ("t", "pose", "desired", "v", "w", "frozen", "leader")

    def save(self, path: str | Path) -> None:
        """An .npz (np.load reads it) whose arrays are deflated only where that pays.

        Poses and commands are noisy float64 that zlib shrinks by 10-25 % at
        several times the cost of writing them; times, references, flags and
        the leader shrink 2 to 100 fold. A 64 kB probe of each array decides.
        """
        # imported here: agents import this module (law_model) and never save a
        # trajectory (zipfile is 0.3 MB of an agent's RSS, measured in a run)
        import zipfile

        with zipfile.ZipFile(path, "w", allowZip64=True) as zf:
            for f in self.FIELDS:
                a = np.asarray(getattr(self, f))
                if a.dtype.hasobject:  # as write_array(allow_pickle=False) refused them
                    raise ValueError(f"{f}: a {a.dtype} array; expected numbers or flags")
                if not a.flags.c_contiguous:
                    a = a.copy(order="C")  # its shape kept (ascontiguousarray makes 0-d 1-d)
                head = io.BytesIO()
                np.lib.format.write_array_header_1_0(
                    head, np.lib.format.header_data_from_array_1_0(a)
                )
                # the array's own bytes, not a copy: write_array into a buffer
                # copied the run's 25 MB twice, into fresh memory (a tenth of
                # the save's time: docs/performance.md, "trajectory.npz unbuffered")
                data = memoryview(a.reshape(-1)).cast("B") if a.size else memoryview(b"")
                probe = head.getvalue() + bytes(data[: max(0, 65536 - head.tell())])
                pays = len(zlib.compress(probe, 1)) < 0.7 * len(probe)
                # the archive's settings for the next entry it opens by name (whose
                # time is 1980-01-01, as np.savez's entries' are)
                zf.compression = zipfile.ZIP_DEFLATED if pays else zipfile.ZIP_STORED
                zf.compresslevel = 1 if pays else None
                size = head.tell() + data.nbytes
                # writestr's margin: a deflated entry may come out larger than it went in
                big = size * 1.05 > zipfile.ZIP64_LIMIT
                with zf.open(f"{f}.npy", "w", force_zip64=big) as out:
                    out.write(head.getvalue())
                    for at in range(0, data.nbytes, _CHUNK):
                        out.write(data[at : at + _CHUNK])

    @staticmethod
    def load(path: str | Path) -> Trajectory:
        with np.load(path) as z:
            return Trajectory(**{f: z[f] for f in Trajectory.FIELDS})

    @staticmethod
    def layout(k: int, n: int) -> list[tuple[str, tuple[int, ...], type, int]]:
        """Each field's (name, shape, dtype, byte offset) for K samples of N robots
        in one buffer of `nbytes(k, n)` bytes, every array 64-byte aligned."""
        shapes = {"t": (k,), "pose": (k, n, 3), "desired": (k, n, 3), "v": (k, n)}
        shapes |= {"w": (k, n), "frozen": (k, n), "leader": (k, 3)}
        out, offset = [], 0
        for f in Trajectory.FIELDS:
            dtype = bool if f == "frozen" else np.float64
            out.append((f, shapes[f], dtype, offset))
            offset += -(-math.prod(shapes[f]) * np.dtype(dtype).itemsize // 64) * 64
        return out

    @staticmethod
    def nbytes(k: int, n: int) -> int:
        _, shape, dtype, offset = Trajectory.layout(k, n)[-1]
        return offset + math.prod(shape) * np.dtype(dtype).itemsize

    @staticmethod
    def empty(k: int, n: int) -> Trajectory:
        """A trajectory of K samples of N robots, its values unset."""
        layout = Trajectory.layout(k, n)
        return Trajectory(**{f: np.empty(shape, dtype) for f, shape, dtype, _ in layout})

    @staticmethod
    def in_buffer(k: int, n: int, buffer: Any) -> Trajectory:
        """A trajectory of K samples of N robots whose arrays live in `buffer`
        (at least nbytes(k, n) writable bytes, e.g. memory shared with a process
        forked after this: zenform/outputs/drawing.py), their values unset."""
        return Trajectory(
            **{
                f: np.ndarray(shape, dtype=dtype, buffer=buffer, offset=offset)
                for f, shape, dtype, offset in Trajectory.layout(k, n)
            }
        )


def samples(sc: Scenario, log_every: int = 1, steps: int | None = None) -> int:
    """How many samples `simulate` records (K of its Trajectory)."""
    k_total = sc.n_steps if steps is None else steps
    return (k_total + log_every - 1) // log_every


def live_desired(leader_pose: FloatArray, displacements: FloatArray) -> FloatArray:
    """(N, 3) live desired poses [x_l + d_x, y_l + d_y, θ_l] (eq 2)."""
    out = np.empty((displacements.shape[0], 3))
    out[:, :2] = leader_pose[:2] + displacements
    out[:, 2] = leader_pose[2]
    return out


# the [network] keys the reference simulator models: neighbour poses' fixed delay
_MODELLED_NETWORK = {"network.delay", f"network.kinds.{LINK_KIND}.delay"}


def unmodelled_key(key: str) -> str | None:
    """Why the reference simulator reads nothing of scenario key `key` (a
    --set/--vary path), or None where it does: a sweep over such a key with
    it would give runs that differ by their seeds alone."""
    if key.startswith("runtime."):
        return (
            "[runtime] is the distributed runtime's (the law runs every step, on the run's clock)"
        )
    if key == "faults" or key.startswith("faults."):
        return "the reference simulator does not carry out [[faults]]"
    if key.startswith("network.") and key not in _MODELLED_NETWORK:
        return f"the reference simulator models only {LINK_KIND} delay of [network]"
    return None


def reference_sensing(sc: Scenario) -> tuple[ReferenceSensing | None, list[str]]:
    """How the reference simulator hears neighbours: None (as the paper, every
    pose current) unless the scenario delays neighbour poses or sets [agent]
    options; plus what of [network] it does not model (said, never ignored
    silently). It models one uniform, fixed neighbour-pose delay, rounded up
    to whole steps as lockstep runs do (docs/reckoning.md)."""
    notes = unmodelled(sc)
    pose = sc.network.params(LINK_KIND, None, None)
    delay = max(0, math.ceil(pose.delay / sc.dt - LOCKSTEP_EPS))
    a = sc.agent
    if delay == 0 and a.is_paper:
        return None, notes
    sensing = ReferenceSensing(
        sc.n_robots,
        sc.dt,
        delay,
        predict=a.dead_reckoning,
        publish_delta=a.publish_delta,
        heartbeat=a.heartbeat,
        publish_near=a.publish_near,
        reach=float(np.max(sc.range)),
        law=law_model(sc) if a.law else None,
    )
    return sensing, notes


def unmodelled(sc: Scenario) -> list[str]:
    """What of the scenario the reference simulator does not model, one note each."""
    net, notes = sc.network, []
    pose = net.params(LINK_KIND, None, None)
    if net.robots or net.robot_kinds or net.links:
        notes.append("per-robot and per-link [network] layers are not modelled")
    if replace_delay(pose) != PERFECT:
        notes.append(f"[network] {LINK_KIND}: only its fixed delay is modelled (no jitter, loss)")
    for kind in KINDS:
        if kind != LINK_KIND and not net.params(kind, None, None).is_perfect:
            notes.append(f"[network] {kind} impairment is not modelled (only {LINK_KIND} delay)")
    if sc.faults:
        kinds = ", ".join(sorted({f.kind for f in sc.faults}))
        notes.append(f"[[faults]] ({kinds}) are not modelled: zenform run carries them out")
    rt = sc.runtime
    if rt.control_rate is not None or rt.agents:
        # the law runs at every physics step on the run's clock here; the agents'
        # rates and clocks are the distributed runtime's (zenform/config/runtime.py)
        notes.append(
            "[runtime] control rates and agents' own clocks are not modelled "
            "(the law runs every step, on the run's clock): zenform run carries them out"
        )
    return notes


def law_model(sc: Scenario) -> LawModel:
    """What predict = "law" knows of the formation: the scenario's."""
    return LawModel.build(
        sc.dt,
        sc.displacements,
        sc.obstacles,
        sc.body_radius(),
        sc.body_range(),
        sc.control,
        sc.leader,
    )


def replace_delay(p: LinkParams) -> LinkParams:
    """p without its delay: what is left is what the reference does not model."""
    return dataclasses.replace(p, delay=0.0)


def simulate(
    sc: Scenario,
    *,
    log_every: int = 1,
    pair_finder: str = "auto",
    progress: Progress | None = None,
    steps: int | None = None,
    sensing: ReferenceSensing | None = None,
    out: Trajectory | None = None,
) -> Trajectory:
    """Run the scenario centrally; returns every `log_every`-th sample.

    `steps` overrides the scenario's number of steps (for benchmarks).
    `sensing` (from `reference_sensing`) models late and sent-on-delta
    neighbour poses; its `sent_steps` then say which poses were sent.
    `out`: the samples are written into its arrays (shaped for `samples(sc,
    log_every, steps)` samples, as `Trajectory.in_buffer` makes them), which
    are returned: report workers read them where they are.
    """
    if log_every < 1:
        raise ValueError(f"log_every = {log_every}: expected an integer >= 1")
    from zenform.law.pairs import make_pair_finder  # scipy only where pairs are searched

    n, m = sc.n_robots, sc.n_obstacles
    k_total = sc.n_steps if steps is None else steps
    if sensing is not None and not sensing.exact:
        # believed positions are not where the robots are: a neighbour list built
        # from them cannot bound the true distances, every pair is looked at
        pair_finder = "dense"
    finder = make_pair_finder(pair_finder, n, sc.obstacles, sc.body_radius(), sc.body_range())
    t_all = np.arange(k_total) * sc.dt
    lead_pose, lead_v, lead_w = sc.leader.states(t_all)

    n_log = samples(sc, log_every, steps)
    if out is not None:
        for f, shape, dtype, _ in Trajectory.layout(n_log, n):
            a = getattr(out, f)
            if a.shape != shape or a.dtype != dtype:
                raise ValueError(
                    f"out.{f}: {a.dtype} {a.shape}; expected {np.dtype(dtype)} {shape}"
                )
    tr = Trajectory.empty(n_log, n) if out is None else out
    tr.t[...] = t_all[::log_every]
    tr.leader[...] = lead_pose[::log_every]
    pose = np.array(sc.poses, dtype=np.float64)
    bodies = np.empty((n + m, 2))
    bodies[n:] = sc.obstacles
    state = FreezeState.initial(n)
    report_every = max(1, k_total // 200)
    block = 1024  # live desired poses are computed a block of steps at a time
    lives = np.empty((block, n, 3))
    # Per step, numpy's call overhead is the cost (n = 15): what does not change
    # is looked up once; times and leader speeds as Python floats (the same values).
    times, speeds, turns = t_all.tolist(), lead_v.tolist(), lead_w.tolist()
    robots, pose_xy = bodies[:n], pose[:, :2]  # views: the robots' rows of bodies, x and y
    log_pose, log_desired, log_v, log_w, log_frozen = tr.pose, tr.desired, tr.v, tr.w, tr.frozen
    params = sc.control
    # the common step (nobody near, nobody frozen) in buffers bound to `pose`,
    # which is then updated in place (control.FreeStep, kinematics.ArcStep);
    # sensing's steps take the general path
    arc = ArcStep(pose, sc.dt)
    # dt: only the loop's integration moves `pose`, so the pair test may skip steps
    free = FreeStep(pose, params, arc.cos_th, arc.sin_th, sc.dt) if sensing is None else None
    frozen_any = False
    for k in range(k_total):
        t = times[k]
        if k % block == 0:  # the same sums as live_desired, vectorised over steps
            b = lead_pose[k : k + block]
            lives[: b.shape[0], :, :2] = b[:, None, :2] + sc.displacements[None]
            lives[: b.shape[0], :, 2] = b[:, None, 2]
        if sensing is None:
            robots[...] = pose_xy
        else:  # where the others believe each robot is (zenform.law.reckoning)
            sensing.publish(k, pose)
            bodies[:n] = sensing.bodies(k)
        pairs = finder.pairs(robots)
        live = lives[k % block]
        if (
            free is not None
            and not frozen_any
            and free(bodies, pairs, live, speeds[k], turns[k], t)
        ):
            v, w, ref, fast = free.v, free.w, live, True
        else:
            step, state, v, w = formation_step(
                pose, bodies, pairs, live, speeds[k], turns[k], state, t, params
            )
            ref, fast = step.ref, False
            frozen_any = bool(count_nonzero(state.frozen))
            if sensing is not None:
                sensing.drove(step.v, step.w)
        if k % log_every == 0:
            s = k // log_every
            log_pose[s] = pose
            log_desired[s] = ref
            log_v[s] = v
            log_w[s] = w
            log_frozen[s] = state.frozen
        if fast:  # ArcStep needs FreeStep's sin θ, cos θ
            arc(v, w, free.vw)
        else:
            pose[...] = integrate_unicycle(pose, v, w, sc.dt)
        if progress is not None and (k % report_every == 0 or k == k_total - 1):
            progress(k + 1, k_total)
    return tr
