"""The virtual leader: publishes its pose and velocities on the simulation clock.

In lockstep it answers worldsim's clock (state of step k for clock k); in
realtime it runs its own loop. The state is evaluated in closed form from
the plan (zenform.law.leader), so it is the reference simulator's to the bit.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from zenform.config.scenario import Scenario
from zenform.config.settings import RunSettings, accept_start, run_control_rate
from zenform.nodes.clocksync import ClockOffset, measure
from zenform.nodes.inbox import Inbox, Subscriptions
from zenform.transport.base import Bus, Subscription
from zenform.transport.wire import (
    Clock,
    Control,
    DropCounter,
    Keys,
    LeaderState,
    encode,
    from_future,
    future_window,
    safe_decode,
    token_ok,
)

_log = logging.getLogger(__name__)


# the clock steps a lockstep leader remembers having answered (a flood of one
# past step's clock is answered once; of many, once per step per ANSWERED others)
ANSWERED = 256


class LeaderNode:
    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        sc: Scenario,
        settings: RunSettings,
        viz: Any = None,
        run_token: str | None = None,
    ) -> None:
        self.bus, self.keys, self.sc, self.settings = bus, keys, sc, settings
        # every drop by reason, clock garbage included; logged at close (the
        # leader has no telemetry stream of its own)
        self.drops = DropCounter()
        self.inbox = Inbox(drops=self.drops)  # a flood overflows it: counted
        self.subs = Subscriptions(bus)
        self.run_token = run_token  # control messages without it are dropped (wire.py)
        self.step = 0  # the newest clock step answered, or the start's (a late joiner)
        self._answered: dict[int, None] = {}  # lockstep: the latest steps answered, in order
        self.started = False
        self.stopped = False
        self.wall0 = 0.0
        # worldsim's wall clock minus ours (zenform.nodes.clocksync): wall0 is worldsim's
        self.offset = ClockOffset()
        self.published = 0
        self.viz = viz  # a zenform.outputs.rerun_log.RerunLogger, or None
        self._viz_every = max(1, round(0.1 / sc.dt))
        self._clock_sub: Subscription | None = None  # worldsim's clock, lockstep only
        self._now = 0.0  # the wall time of the poll running (a start's wall0 is judged by it)

    def start(self) -> None:
        cb = self.inbox.callback
        # worldsim's clock paces the leader in lockstep only: a realtime start closes it
        # (a callback per step would wake this process's Python 100 times a second)
        self._clock_sub = self.subs.add(self.bus.subscribe(self.keys.clock(), cb("clock")))
        self.subs.add(self.bus.subscribe(self.keys.control(), cb("control")))
        self.subs.add(self.bus.liveliness_token(self.keys.leader_alive()))
        for data in self.bus.query(self.keys.run_state(), timeout=1.0):  # a restarted leader
            self.inbox.put("control", self.keys.control(), data)

    def close(self) -> None:
        if self.drops.total:
            _log.warning("leader: dropped messages by reason %s", self.drops.snapshot())
        self.subs.close()
        if self.viz is not None:
            try:
                self.viz.close()
            except RuntimeError as exc:  # an unreachable viewer must not fail the leader
                _log.warning("leader: live view not closed cleanly (%s)", exc)

    def poll(self, now: float) -> None:
        self._now = now
        for kind, key, payload, _ in self.inbox.drain():
            self._handle(kind, key, payload)

    def _handle(self, kind: str, key: str, payload: Any) -> None:
        if kind == "control":
            msg = safe_decode(payload, Control, key, self.drops)
            if msg is None or not token_ok(msg.params, self.run_token, self.drops):
                return
            if msg.command == "start":
                accepted = (self.settings, self.wall0) if self.started else None
                # judged by the clock the leader runs on (poll's now), as the agent's
                start = accept_start(msg.params, "leader", self.drops, self._now, accepted)
                if start is None:
                    return
                (self.settings, self.wall0), self.started = start, True
                self.step = max(self.step, msg.step)
                if self.settings.mode == "lockstep" and 0 <= msg.step <= self.sc.n_steps:
                    # a leader restarted mid-run missed its step's clock: worldsim
                    # would wait a step timeout for its state (at the start: step
                    # 0's). A step of the run only: a forged one of 2^62 put t
                    # beyond the wire's bound, and its encode killed the leader
                    self._answer(msg.step)
                if self.settings.mode == "realtime":  # its clock drives the publications
                    self.offset = measure(self.bus, self.keys, self.inbox.clock, drops=self.drops)
                    if self._clock_sub is not None:
                        self._clock_sub.close()
                        self._clock_sub = None
            elif msg.command == "stop":
                self.stopped = True
        elif kind == "clock":  # decoded whenever heard (until a realtime start): garbage is counted
            msg = safe_decode(payload, Clock, key, self.drops)
            if msg is None or self.settings.mode != "lockstep":
                return
            window = future_window(self.sc.dt, self.settings.speed)
            if from_future(msg.step, self.step, window, self.drops):
                return
            if msg.running:
                self._answer(msg.step)

    def _answer(self, step: int) -> None:
        """Lockstep: publish the state of `step`, once."""
        # each step once: a flood of forged clocks of a past step made it
        # publish ~9,000 states a second, and the run crawled at a step a
        # second. Not "each step above the newest answered": two forged
        # clocks ahead then silenced it for every real step between.
        if step in self._answered:
            return
        if len(self._answered) == ANSWERED:
            self._answered.pop(next(iter(self._answered)))  # the oldest
        self._answered[step] = None
        self.step = max(self.step, step)
        # the step's own time (worldsim's t is step × dt): a forged clock's
        # t of 1e12 put the leader beyond the wire's bound, and its encode
        # then killed it
        self.publish(step, step * self.sc.dt)

    def publish(self, step: int, t: float) -> None:
        pose, v, w = self.sc.leader.states(t)
        msg = LeaderState(
            step=step,
            t=t,
            x=float(pose[0]),
            y=float(pose[1]),
            theta=float(pose[2]),
            v=float(v),
            w=float(w),
            t_wall=time.time() + self.offset.offset,
            seq=self.published,  # states published before this one
        )
        self.bus.publish(self.keys.leader(), encode(msg))
        self.published += 1
        if self.viz is not None and step % self._viz_every == 0:
            self.viz.log_leader(t, pose)

    def tick_period(self) -> float | None:
        if not self.started or self.stopped or self.settings.mode != "realtime":
            return None
        return self.period()

    def anchor(self) -> float:
        wall0 = self.wall0 - self.offset.offset  # on our own clock
        return wall0 + self.settings.leader_phase * self.period()

    def period(self) -> float:
        """Wall seconds between two realtime publications."""
        return 1.0 / (run_control_rate(self.sc, self.settings) * self.settings.speed)

    def tick(self, now: float) -> None:
        """Realtime: publish the state of the current simulation time."""
        now += self.offset.offset  # on worldsim's clock, as wall0
        if not self.started or self.stopped or now < self.wall0:
            return
        t = (now - self.wall0) * self.settings.speed
        self.publish(int(t / self.sc.dt), t)
