"""Dead reckoning and send-on-delta: what a robot knows of a neighbour it hears late.

Beyond the paper (docs/reckoning.md): the law assumes neighbour positions are
current. Here a neighbour's pose is a stamped sample (x, y, θ at time t) with
the velocities (v, ω) the neighbour was driving when it sent it. A receiver
with `predict = "dead_reckoning"` moves that sample along the exact unicycle
arc to its own present; with "none" it uses the sample where it is. A sender
with `publish_delta` > 0 publishes only when the receivers' estimate of it
(the same model they use) would be more than `publish_delta` off, and at least
every `heartbeat` s; with `publish_near` also at every tick while a neighbour
may be within APF range, where a pose's error changes the law's output.
With `predict = "law"` a receiver does not hold a neighbour's last command:
it runs the law itself, for every robot, from the poses it heard to its
present (`LawPredictor`, docs/reckoning.md "predict = law").

These pure functions are the single definition used by the distributed agent
(zenform.nodes.agent) and by the reference simulator (zenform.law.simulate,
through `ReferenceSensing`), so both answer the same question.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from zenform.law.control import (
    BoolArray,
    ControlParams,
    FreeStep,
    FreezeState,
    PairSet,
    formation_step,
)
from zenform.law.kinematics import (
    STRAIGHT_EPS,
    ArcStep,
    FloatArray,
    count_nonzero,
    integrate_unicycle,
)
from zenform.law.leader import LeaderPlan
from zenform.law.pairs import DensePairs

# A heartbeat "due" at exactly t_pub + heartbeat must not slip a step to float
# rounding (k·dt − s·dt = 0.99999...).
_TIME_TOL = 1e-9
# Far enough that no APF range reaches it: a robot not heard of yet (docs/reckoning.md).
UNHEARD = 1e12


@dataclass(frozen=True)
class Sample:
    """A neighbour's pose as heard: position (m), heading (rad), its stamp t (s
    of the run's time) and the (v m/s, ω rad/s) it was driving at t."""

    x: float
    y: float
    theta: float
    t: float
    v: float = 0.0
    w: float = 0.0


def arc(x: float, y: float, theta: float, v: float, w: float, tau: float) -> tuple[float, float]:
    """The position reached from (x, y, θ) after tau s at constant (v, ω): the
    exact arc, the same closed form as zenform.law.kinematics (eq 1)."""
    x1, y1, _ = arc_pose(x, y, theta, v, w, tau)
    return x1, y1


def arc_pose(
    x: float, y: float, theta: float, v: float, w: float, tau: float
) -> tuple[float, float, float]:
    """The pose reached from (x, y, θ) after tau s at constant (v, ω), θ
    unwrapped (the law takes sin, cos and wrapped differences of it)."""
    dth = w * tau
    th1 = theta + dth
    if abs(dth) > STRAIGHT_EPS:
        ratio = v * tau / dth
        return (
            x + ratio * (math.sin(th1) - math.sin(theta)),
            y + ratio * (math.cos(theta) - math.cos(th1)),
            th1,
        )
    mid = theta + 0.5 * dth
    return x + v * tau * math.cos(mid), y + v * tau * math.sin(mid), th1


def own_pose(
    x: float,
    y: float,
    theta: float,
    t: float,
    held: Sequence[tuple[float, float, float]],
    until: float,
) -> tuple[float, float, float]:
    """predict_own: a robot's pose at `until` from its pose (x, y, θ) at t and
    the commands its base held meanwhile, `held` as (from when, v, ω) in time
    order (docs/reckoning.md, "predict_own"). Before the first the base held
    nothing (0, 0); an `until` at or before t leaves the pose as it is."""
    v = w = 0.0
    k = 0
    while k < len(held) and held[k][0] <= t:
        _, v, w = held[k]
        k += 1
    while t < until:
        end = until if k == len(held) else min(until, held[k][0])
        x, y, theta = arc_pose(x, y, theta, v, w, end - t)
        t = end
        if k < len(held):
            _, v, w = held[k]
            k += 1
    return x, y, theta


def horizon(tau: float, heartbeat: float) -> float:
    """How far ahead an estimate runs: tau, but never past one heartbeat. A
    sender that missed its heartbeat has stopped or gone; its estimate holds
    where one heartbeat took it instead of running away."""
    return max(0.0, min(tau, heartbeat)) if heartbeat > 0 else max(0.0, tau)


def estimate(s: Sample, t: float, predict: bool, heartbeat: float) -> tuple[float, float]:
    """Where a receiver believes the neighbour is at time t."""
    if not predict:
        return s.x, s.y
    return arc(s.x, s.y, s.theta, s.v, s.w, horizon(t - s.t, heartbeat))


def should_send(
    last: Sample | None,
    x: float,
    y: float,
    t: float,
    *,
    delta: float,
    heartbeat: float,
    predict: bool,
) -> bool:
    """Send-on-delta: publish the pose (x, y) at t? Always when delta is 0
    (every tick, the paper's law) and for the first pose; then when the
    heartbeat is due or the receivers' estimate of `last` is more than delta off."""
    if delta <= 0.0 or last is None:
        return True
    if heartbeat > 0 and t - last.t >= heartbeat - _TIME_TOL:
        return True
    ex, ey = estimate(last, t, predict, heartbeat)
    return (x - ex) ** 2 + (y - ey) ** 2 > delta * delta


def near(
    x: float,
    y: float,
    v: float,
    others: Iterable[tuple[float, float, float]],
    *,
    reach: float,
    delta: float,
    dt: float,
) -> bool:
    """`publish_near`: may a neighbour be within APF range of this robot at (x, y)
    before its next pose? others: each neighbour as believed (x, y) with the
    speed its pose carries. A neighbour believed within reach (the largest R)
    + delta (how far off the sender's own belief of it may be) + one step of
    both robots' speeds is near. Squared distances, so that the reference and
    the agents decide alike to the last bit (docs/reckoning.md)."""
    for ox, oy, ov in others:
        lim = reach + delta + (abs(v) + abs(ov)) * dt
        dx, dy = ox - x, oy - y
        if dx * dx + dy * dy < lim * lim:
            return True
    return False


def usable(step: int, now_step: int, delay_steps: int, on_delta: bool) -> bool:
    """Lockstep: may a pose of `step` be used at `now_step`? It is delivered
    `delay_steps` after it was sent; with send-on-delta nobody waits for a pose
    that may never come, so only poses sent before this step count (they are
    in before worldsim's barrier lets this step start: docs/reckoning.md)."""
    return step + delay_steps <= now_step and (not on_delta or step < now_step)


class ReferenceSensing:
    """The reference simulator's model of the distributed agents' hearing.

    Every robot publishes a pose at each step (send-on-delta deciding which are
    sent), carrying the command it drove over the step before; a pose sent at
    step s reaches every other robot at step s + delay_steps (a uniform,
    fixed neighbour-pose delay). `bodies(k)` is where the receivers believe each
    robot is at step k (UNHEARD for one not heard of yet).
    """

    def __init__(
        self,
        n: int,
        dt: float,
        delay_steps: int,
        *,
        predict: bool,
        publish_delta: float,
        heartbeat: float,
        publish_near: bool = False,
        reach: float = 0.0,
        law: LawModel | None = None,
    ) -> None:
        self.n, self.dt, self.delay = n, dt, delay_steps
        self.predict, self.delta, self.heartbeat = predict, publish_delta, heartbeat
        self.on_delta = publish_delta > 0
        self.near, self.reach = publish_near and self.on_delta, reach  # reach: the largest R
        self._last: list[Sample | None] = [None] * n  # the newest pose each robot sent
        self._sent: list[list[tuple[int, Sample]]] = [[] for _ in range(n)]  # (step, pose)
        self._cmd = np.zeros((n, 2))  # the command each robot drove over the last step
        self.sent_steps: list[list[int]] = [[] for _ in range(n)]  # steps each robot sent at
        # predict = "law": every robot's poses of the last delay_steps + 1 steps
        self.law = None if law is None else LawPredictor(law, delay_steps + 2)
        self._poses: dict[int, FloatArray] = {}

    @property
    def exact(self) -> bool:
        """True if robots hear each other as the paper assumes (bodies = poses)."""
        return self.delay == 0 and not self.on_delta

    def publish(self, k: int, pose: FloatArray) -> None:
        """Step k's poses: each robot sends its pose if send-on-delta says so."""
        if self.law is not None:  # every pose is sent (publish_delta = 0)
            self._poses[k] = np.array(pose, dtype=np.float64)
            self._poses.pop(k - self.delay - 1, None)
            for j in range(self.n):
                self.sent_steps[j].append(k)
            return
        t = k * self.dt
        heard = self._heard(k) if self.near else []
        for j in range(self.n):
            x, y, th = float(pose[j, 0]), float(pose[j, 1]), float(pose[j, 2])
            last = self._last[j]
            close = self.near and near(
                x,
                y,
                float(self._cmd[j, 0]),
                (h for i, h in heard if i != j),
                reach=self.reach,
                delta=self.delta,
                dt=self.dt,
            )
            if not close and not should_send(
                last, x, y, t, delta=self.delta, heartbeat=self.heartbeat, predict=self.predict
            ):
                continue
            s = Sample(x, y, th, t, float(self._cmd[j, 0]), float(self._cmd[j, 1]))
            self._last[j] = s
            self._sent[j].append((k, s))
            self.sent_steps[j].append(k)

    def _newest(self, j: int, k: int) -> Sample | None:
        """Robot j's newest pose usable at step k (older ones are never needed again)."""
        sent = self._sent[j]
        for idx in range(len(sent) - 1, -1, -1):
            if usable(sent[idx][0], k, self.delay, self.on_delta):
                if idx > 0:
                    del sent[:idx]
                return sent[0][1]
        return None

    def _heard(self, k: int) -> list[tuple[int, tuple[float, float, float]]]:
        """Each robot heard of by step k: (j, (believed x, y, the speed its pose carries))."""
        t = k * self.dt
        out = []
        for j in range(self.n):
            s = self._newest(j, k)
            if s is not None:
                out.append((j, (*estimate(s, t, self.predict, self.heartbeat), s.v)))
        return out

    def bodies(self, k: int) -> FloatArray:
        """(n, 2) the positions the receivers use at step k."""
        if self.law is not None:
            # every robot's copy starts where the scenario starts it; the newest
            # poses heard are step k − D's (zenform.law.reckoning.LawPredictor)
            law = self.law
            if law.step < 0:
                law.start(0, self._poses[0], np.ones(self.n, dtype=bool))
            if k >= self.delay:
                s = k - self.delay
                law.heard_all((j, s, *p) for j, p in enumerate(self._poses[s].tolist()))
            return law.advance(k)[:, :2]
        out = np.full((self.n, 2), UNHEARD)
        for j, (x, y, _) in self._heard(k):
            out[j] = (x, y)
        return out

    def drove(self, v: FloatArray, w: FloatArray) -> None:
        """The commands of this step: what the next step's poses carry."""
        self._cmd[:, 0] = v
        self._cmd[:, 1] = w


# --- predict = "law": every robot's law run forward from the poses heard -----


@dataclass(frozen=True)
class LawModel:
    """The formation as every robot knows it from the scenario file: what running
    the law for the others needs (docs/reckoning.md, "predict = law").

    displacements (n, 2) m; obstacles (m, 2) centres; pairs: every robot
    against every other body, as the reference's dense finder orders them.
    """

    dt: float
    displacements: FloatArray
    obstacles: FloatArray
    pairs: PairSet
    params: ControlParams
    leader: LeaderPlan

    @staticmethod
    def build(
        dt: float,
        displacements: FloatArray,
        obstacles: FloatArray,
        body_r: FloatArray,
        body_R: FloatArray,
        params: ControlParams,
        leader: LeaderPlan,
    ) -> LawModel:
        n = displacements.shape[0]
        pairs = DensePairs(n, body_r, body_R).pairs(np.empty((n, 2)))
        return LawModel(dt, displacements, obstacles, pairs, params, leader)

    @property
    def n(self) -> int:
        return int(self.displacements.shape[0])


class LawPredictor:
    """Where every robot is at step k, from poses heard at earlier steps.

    A Smith predictor for the formation (docs/reckoning.md, "predict = law").
    Under a delay of D steps, what robot j did over the last D steps it
    decided from poses at least D steps old, which the receiver has heard too;
    everything else the law needs is in the scenario file. So the receiver
    keeps its own copy of the whole formation, started where the scenario
    starts every robot and stepped by the law once per step of the run, and
    corrects a robot's copy whenever it hears that robot: by how far the pose
    heard is from where the copy had it at that pose's step. With the model
    right (one fixed delay, every robot predicting alike), every correction is
    0 and the copy is where the robots are. The copy keeps every robot's
    Assumption 2 state too (not on the wire).

    `window` steps of the copy are kept, to compare poses that old against.
    """

    def __init__(self, model: LawModel, window: int) -> None:
        self.model, self.window = model, max(2, window)
        n = model.n
        self.step = -1  # the step the copy is at (-1: not started)
        self._poses = np.full((self.window, n, 3), UNHEARD)  # ring, by step % window
        self._state = FreezeState.initial(n)  # Assumption 2, entering `step`
        self.moving = np.zeros(n, dtype=bool)  # rows the law steps (others are held)
        self._applied = np.full(n, -1)  # the newest step a robot was corrected at
        self._pending: dict[int, tuple[int, int, float, float, float]] = {}  # by robot
        self._lead: tuple[int, list[list[float]], list[float], list[float]] = (0, [], [], [])
        # poses heard that were not where the copy had them, and how far (m)
        self.corrections = 0
        self.correction_sq = 0.0  # the sum of their squared distances
        self.correction_max = 0.0
        self._bodies = np.empty((n + model.obstacles.shape[0], 2))
        self._bodies[n:] = model.obstacles
        # the copy's poses while it steps, and the reference loop's fast step on
        # them (zenform.law.simulate: FreeStep, ArcStep, the same bits)
        self._pose = np.empty((n, 3))
        self._arc = ArcStep(self._pose, model.dt)
        self._free = FreeStep(self._pose, model.params, self._arc.cos_th, self._arc.sin_th)

    def start(self, k0: int, poses: FloatArray, moving: BoolArray) -> None:
        """Begin the copy at step k0 with robots at poses (n, 3); rows not moving
        stay where they are (not heard from: at UNHEARD)."""
        self.step = k0
        self._poses[k0 % self.window] = poses
        self.moving = np.array(moving, dtype=bool)
        self._applied[:] = -1
        self._pending.clear()

    def now(self) -> FloatArray:
        """(n, 3) the copy's poses at its step."""
        return self._poses[self.step % self.window]

    def at(self, k: int) -> FloatArray:
        """(n, 3) the copy's poses at step k, one of the last `window` steps."""
        if not self.step - self.window < k <= self.step:
            raise ValueError(f"step {k}: expected one of the last {self.window} up to {self.step}")
        return self._poses[k % self.window].copy()

    def heard_all(self, poses: Iterable[tuple[int, int, float, float, float]]) -> None:
        """Poses heard, each (j, step k, x, y, θ): the copy moves j's rows from
        step k on by how far they were off (a robot heard for the first time is
        placed there). A pose of a step the copy has not reached yet is taken
        when it gets there. Poses older than the window, or than one already
        taken of the same robot, change nothing."""
        if self.step < 0:
            return
        oldest = self.step - self.window + 1
        for p in poses:  # one per robot: its newest
            j = p[0]
            fresh = p[1] > self._applied[j] and p[1] >= oldest
            if fresh and (j not in self._pending or p[1] > self._pending[j][1]):
                self._pending[j] = p
        self._take()

    def _take(self) -> None:
        """Apply the pending poses of steps the copy has reached."""
        take = [p for p in self._pending.values() if p[1] <= self.step]
        if not take:
            return
        for p in take:
            del self._pending[p[0]]
        w = self.window
        js = np.array([p[0] for p in take])
        ks = np.array([p[1] for p in take])
        self._applied[js] = ks
        heard = np.array([p[2:] for p in take], dtype=np.float64)
        # each ring slot's step, and which of them are at or after each pose's step
        slot_step = self.step - (self.step - np.arange(w)) % w
        later = slot_step[:, None] >= ks[None, :]  # (window, poses)
        new = ~self.moving[js]
        err = heard - self._poses[ks % w, js]
        if new.any():  # placed where heard, standing, up to now
            for c in np.flatnonzero(new):
                self._poses[later[:, c], js[c]] = heard[c]
            self.moving[js[new]] = True
            err[new] = 0.0
        off = err.any(axis=1)
        if off.any():
            self.corrections += int(off.sum())
            d2 = err[off, 0] ** 2 + err[off, 1] ** 2
            self.correction_sq += float(d2.sum())
            self.correction_max = max(self.correction_max, math.sqrt(float(d2.max())))
            shift = np.zeros((w, self.model.n, 3))
            shift[:, js[off]] = later[:, off, None] * err[off][None]
            self._poses += shift

    def hold(self, j: int, x: float, y: float, theta: float) -> None:
        """Robot j is held at (x, y, θ) from now on (silent too long, or gone)."""
        self.moving[j] = False
        self._poses[self.step % self.window, j] = (x, y, theta)

    def _leader(self, s: int) -> tuple[float, float, float, float, float]:
        """The leader's pose and speeds at step s, in closed form (the same
        numbers as the reference's vectorised plan, zenform/law/leader.py),
        computed 256 steps at a time."""
        k0, lp, lv, lw = self._lead
        if not k0 <= s < k0 + len(lv):
            pose, v, w = self.model.leader.states(np.arange(s, s + 256) * self.model.dt)
            k0, lp, lv, lw = self._lead = (s, pose.tolist(), v.tolist(), w.tolist())
        i = s - k0
        return lp[i][0], lp[i][1], lp[i][2], lv[i], lw[i]

    def advance(self, k: int) -> FloatArray:
        """(n, 3) the copy stepped by the law up to step k (never backwards)."""
        md = self.model
        n, dt = md.n, md.dt
        if k <= self.step:
            return self.now().copy()
        pose, free, arc = self._pose, self._free, self._arc
        pose[...] = self.now()
        state = self._state
        frozen_any = bool(count_nonzero(state.frozen))
        bodies = self._bodies
        live = np.empty((n, 3))
        moving, still = self.moving, not self.moving.all()
        for s in range(self.step, k):
            l_x, l_y, l_th, v_l, w_l = self._leader(s)
            # one step of zenform.law.simulate's loop (the same steps)
            live[:, 0] = l_x + md.displacements[:, 0]
            live[:, 1] = l_y + md.displacements[:, 1]
            live[:, 2] = l_th
            bodies[:n] = pose[:, :2]
            if not frozen_any and free(bodies, md.pairs, live, v_l, w_l, s * dt):
                v, w, fast = free.v, free.w, not still
            else:
                _, state, v, w = formation_step(
                    pose, bodies, md.pairs, live, v_l, w_l, state, s * dt, md.params
                )
                frozen_any, fast = bool(count_nonzero(state.frozen)), False
            if still:
                v, w = np.where(moving, v, 0.0), np.where(moving, w, 0.0)
            if fast:  # ArcStep needs FreeStep's sin θ, cos θ
                arc(v, w)
            else:
                pose[...] = integrate_unicycle(pose, v, w, dt)
            self._poses[(s + 1) % self.window] = pose
            self.step = s + 1
            if self._pending:  # poses of the step just reached, heard before it was
                self._take()
                pose[...] = self.now()
                still = not moving.all()
        self._state = state
        return pose.copy()
