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

These pure functions are the single definition used by the distributed agent
(zenform.nodes.agent) and by the reference simulator (zenform.law.simulate,
through `ReferenceSensing`), so both answer the same question.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from zenform.law.kinematics import STRAIGHT_EPS, FloatArray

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
    dth = w * tau
    if abs(dth) > STRAIGHT_EPS:
        ratio = v * tau / dth
        th1 = theta + dth
        return x + ratio * (math.sin(th1) - math.sin(theta)), y + ratio * (
            math.cos(theta) - math.cos(th1)
        )
    mid = theta + 0.5 * dth
    return x + v * tau * math.cos(mid), y + v * tau * math.sin(mid)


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
    ) -> None:
        self.n, self.dt, self.delay = n, dt, delay_steps
        self.predict, self.delta, self.heartbeat = predict, publish_delta, heartbeat
        self.on_delta = publish_delta > 0
        self.near, self.reach = publish_near and self.on_delta, reach  # reach: the largest R
        self._last: list[Sample | None] = [None] * n  # the newest pose each robot sent
        self._sent: list[list[tuple[int, Sample]]] = [[] for _ in range(n)]  # (step, pose)
        self._cmd = np.zeros((n, 2))  # the command each robot drove over the last step
        self.sent_steps: list[list[int]] = [[] for _ in range(n)]  # steps each robot sent at

    @property
    def exact(self) -> bool:
        """True if robots hear each other as the paper assumes (bodies = poses)."""
        return self.delay == 0 and not self.on_delta

    def publish(self, k: int, pose: FloatArray) -> None:
        """Step k's poses: each robot sends its pose if send-on-delta says so."""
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
        out = np.full((self.n, 2), UNHEARD)
        for j, (x, y, _) in self._heard(k):
            out[j] = (x, y)
        return out

    def drove(self, v: FloatArray, w: FloatArray) -> None:
        """The commands of this step: what the next step's poses carry."""
        self._cmd[:, 0] = v
        self._cmd[:, 1] = w
