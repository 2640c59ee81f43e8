"""worldsim: the ground truth, the clock and the recorder of a distributed run.

It integrates every robot with its latest command (physics.py), sends each
robot its own measured pose, serves the obstacle list and the robot slots
(slots.py), stops a robot whose commands stop arriving (watchdog.py), detects
collisions (collisions.py) and records everything. This module wires those
parts to the bus and runs the phases: waiting → running → draining → done.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from zenform.config.scenario import Scenario, write_scenario
from zenform.config.settings import RunSettings
from zenform.experiments.faults import (
    REPORT,
    pose_feed_cut,
    process_schedule,
    read_fault_report,
    robots_mask,
)
from zenform.experiments.netfilter import NetFilter
from zenform.nodes.inbox import Inbox, Subscriptions
from zenform.nodes.world.collisions import Collisions
from zenform.nodes.world.events import fault_edges
from zenform.nodes.world.latency import Latency
from zenform.nodes.world.physics import Physics
from zenform.nodes.world.slots import Slots
from zenform.nodes.world.status import Status, figures
from zenform.nodes.world.view import LiveView
from zenform.nodes.world.watchdog import Watchdog
from zenform.outputs.histogram import Histogram
from zenform.outputs.recording import Recorder, load_record
from zenform.outputs.results import dropped_summary, write_json, write_results
from zenform.transport.base import Bus
from zenform.transport.wire import (
    NO_ROBOT,
    Clock,
    Command,
    Control,
    DropCounter,
    GapCounter,
    Keys,
    LeaderState,
    Obstacles,
    Pose,
    SeqGaps,
    Telemetry,
    encode,
    encode_fields,
    fitted,
    from_future,
    future_window,
    link_name,
    safe_decode,
    token_ok,
    with_token,
)

WAITING, RUNNING, DRAINING, DONE = "waiting", "running", "draining", "done"
_log = logging.getLogger(__name__)
MAX_COUNT = 2**53  # the largest count an agent's summary may hold (a float's exact ints)


@dataclass(frozen=True)
class _StepDone:
    """Step k as it was integrated, until _record_step records it."""

    step: int
    t: float
    pose: np.ndarray  # (n, 3) at step k
    desired: np.ndarray
    frozen: np.ndarray
    cmd: np.ndarray  # (n, 2) the commands of the step (Physics.step_cmd)
    held: np.ndarray  # (n, 2) the commands held at its start


class WorldNode:
    """worldsim for scenario `sc`. `start()`, then `poll(now)`; in realtime
    also `tick(now)` every dt/speed wall seconds."""

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        sc: Scenario,
        settings: RunSettings,
        out: str | Path,
        *,
        expected: set[int] | None = None,
        drain_timeout: float = 2.0,
        report: bool = True,
        viz: Any = None,
        viz_period: float = 0.1,
        run_token: str | None = None,
        executor: bool = True,
    ) -> None:
        self.bus, self.keys, self.sc, self.settings = bus, keys, sc, settings
        self._odom_keys = [keys.odom(i) for i in range(sc.n_robots)]
        self._odom_seq = [0] * sc.n_robots  # odometries published to each robot (wire seq)
        self.run_token = run_token  # put in every control / status message (wire.py)
        self.duplicated: set[int] = set()  # robots commanded twice for one step (lockstep)
        self.stop_reason: str | None = None  # why the run ended early (stop), if it did
        self._held: dict[int, Command] = {}  # each robot's command latched last, as sent
        self.out = Path(out)
        self.n = sc.n_robots
        self.expected = set(range(self.n)) if expected is None else set(expected)
        self.drops = DropCounter()
        self.inbox = Inbox(drops=self.drops)  # a flood overflows it: counted
        self.subs = Subscriptions(bus)
        self.recorder = Recorder(self.out, self.n)
        self.net = NetFilter(sc, "world", settings.mode)
        self.faults = sc.faults
        # lockstep with an executor of the process faults (launcher, in-memory
        # runner): a fault's step is held until the executor reports it, since
        # the launcher sees the run's time only through status (0.2 s apart)
        self.hold_faults = executor and settings.mode == "lockstep"
        self._reported: set[tuple[int, str]] = set()  # (fault index, edge) reported
        # (fault index, edge) → its step: a report is taken once, and only from its step on
        self._edge_step = {
            (n, e): k for k, n, _, e in process_schedule(sc.faults, sc.dt, sc.n_steps)
        }
        self._given_up: set[int] = set()  # steps whose reports did not come in time
        self.physics = Physics(sc.poses, sc.dt, sc.control.v_max, sc.control.w_max)
        self._clamping: set[int] = set()  # robots whose last command was clamped
        # commands and leader states lost: from step gaps in lockstep, seq gaps in realtime
        if settings.mode == "lockstep":
            self.gaps: GapCounter = GapCounter()
        else:
            self.gaps = seqs = SeqGaps(sc.dt, sc.network.likely_hold(("command", "leader")))
            seqs.max_rate = seqs.rate(settings.speed)
        # lockstep's watchdog counts steps of simulation time, realtime's wall seconds
        self.watchdog = Watchdog(self.n, settings.watchdog, sc.dt, settings.mode == "lockstep")
        self.slots = Slots(self.expected)
        self.contacts = Collisions(sc.radius, sc.obstacles, sc.obstacle_radius)
        self.latencies = Latency(self.n, sc.duration)
        self.status = Status()
        self.view = LiveView(viz, sc, viz_period)
        self.arrived_cmd = np.full(self.n, -1, dtype=np.int64)  # before impairment
        self._start_params: dict[str, Any] | None = None
        self.tel_step = np.full(self.n, -1, dtype=np.int64)
        self.tel_values: list[dict[str, Any]] = [{} for _ in range(self.n)]
        self.leader = np.full(3, np.nan)
        self.leader_step = -1
        self.leader_alive = False
        # lockstep: what a step timed out on is not waited for again until it is
        # heard, so a stopped agent or leader costs one step timeout, not one a step
        self.late: set[int] = set()
        self.leader_late = False
        self.summaries: dict[int, dict[str, Any]] = {}
        self.step = 0
        self.n_steps = sc.n_steps
        self.phase = WAITING
        self.phase_since = -math.inf
        self.step_since = -math.inf
        self.wall0 = 0.0
        self.drain_timeout = drain_timeout
        self.report = report
        self.step_timeouts = 0
        self.metrics: dict[str, Any] = {}

    # --- the parts' figures, under the names the node always had -----------------

    @property
    def pose(self) -> np.ndarray:
        return self.physics.pose

    @property
    def cmd(self) -> np.ndarray:
        return self.physics.cmd

    @property
    def alive(self) -> set[int]:
        return self.slots.alive

    @property
    def _reserved(self) -> dict[int, tuple[str, float]]:
        return self.slots.reserved

    @property
    def collisions(self) -> int:
        return self.contacts.count

    @property
    def min_distance(self) -> float:
        return self.contacts.min_distance

    @property
    def watchdog_stops(self) -> int:
        return self.watchdog.stops

    @property
    def sense_act(self) -> Histogram:
        return self.latencies.sense_act

    # --- set-up -----------------------------------------------------------------

    def start(self, now: float) -> None:
        # first of all, what the recording means: a killed run can still be rebuilt
        write_scenario(self.sc, self.out / "scenario.toml")
        k, cb = self.keys, self.inbox.callback

        obstacles = tuple(
            (float(p[0]), float(p[1]), float(r), float(R))
            for p, r, R in zip(
                self.sc.obstacles, self.sc.obstacle_radius, self.sc.obstacle_range, strict=True
            )
        )
        reply = encode(Obstacles(step=0, t=0.0, obstacles=obstacles))
        # world/time before obstacles: an agent asks for its clock offset once
        # its obstacle query was answered (zenform.nodes.clocksync)
        self.subs.add(self.bus.queryable(k.time(), self._time))
        self.subs.add(self.bus.queryable(k.obstacles(), lambda key, payload: reply))
        # a process (re)started mid-run asks how the run goes: the start message
        self.subs.add(self.bus.queryable(k.run_state(), self._run_state))
        self.subs.add(self.bus.queryable(k.slots(), self._claim))
        # commands are stamped on arrival (sense→act); in realtime the side
        # streams wait in rings for the next tick, with no wake-up per sample
        side = 16 * self.n + 16 if self.settings.mode == "realtime" else 0
        self.subs.add(self.bus.subscribe(k.all_cmds(), cb("cmd")))
        self.subs.add(self.bus.subscribe(k.all_telemetry(), cb("telemetry"), deferred=side))
        self.subs.add(self.bus.subscribe(k.leader(), cb("leader"), deferred=side and 16))
        self.subs.add(self.bus.watch_liveliness(k.all_alive(), cb("alive")))
        self.subs.add(self.bus.watch_liveliness(k.leader_alive(), cb("leader_alive")))
        # the process faults' executor (launcher, in-memory runner) reports here
        self.subs.add(self.bus.subscribe(k.control(), cb("control")))
        self.subs.add(self.bus.liveliness_token(k.world_alive()))
        self.phase_since = now
        self.view.start()
        self._event(0.0, "world_started", robots=self.n, mode=self.settings.mode)

    def close(self) -> None:
        self.subs.close()

    @property
    def done(self) -> bool:
        return self.phase == DONE

    def tick_period(self) -> float | None:
        if self.phase != RUNNING or self.settings.mode != "realtime":
            return None
        return self.sc.dt / self.settings.speed

    def stop(self, now: float, reason: str = "stopped") -> None:
        """End the run early (SIGINT/SIGTERM): tell everyone, then write results."""
        if self.phase in (DRAINING, DONE):
            return
        self.stop_reason = reason
        self._event(self.step * self.sc.dt, "run_interrupted", reason=reason)
        self.bus.publish(self.keys.control(), self._control("stop"))
        self.phase, self.phase_since = DRAINING, now

    # --- input --------------------------------------------------------------------

    def poll(self, now: float) -> None:
        self.bus.pump()
        for kind, key, payload, arrival in self.inbox.drain():
            self._handle(kind, key, payload, arrival)
        if self.phase == WAITING:
            ready = self.expected <= self.alive and self.leader_alive
            if ready or now - self.phase_since > self.settings.start_timeout:
                self._begin(now, ready)
        elif self.phase == RUNNING and self.settings.mode == "lockstep":
            self._lockstep_advance(now)
        elif self.phase == DRAINING:
            waiting_for = (self.expected & self.alive) - set(self.summaries)
            if not waiting_for or now - self.phase_since > self.drain_timeout:
                self._finish(now)

    def _control(self, command: str, params: dict[str, Any] | None = None, step: int = 0) -> bytes:
        """A control message of this run, with its token."""
        p = with_token(params or {}, self.run_token)
        return encode(Control(command=command, params=p, step=step, t=step * self.sc.dt))

    def _run_state(self, key: str, payload: bytes) -> bytes | None:
        """The start message while the run is on, stamped with the current step (a
        process joining late takes its clock from it: the future window), with the
        robots alive now (on the bus's thread: list() copies the set in one step)."""
        if self._start_params is None:
            return None
        params = {**self._start_params, "alive": robots_mask(list(self.alive))}
        return self._control("start", params, step=self.step)

    def _time(self, key: str, payload: bytes) -> bytes:
        """worldsim's wall clock, for the others' clock offsets (zenform.nodes.clocksync)."""
        t = self.step * self.sc.dt
        running = self.phase == RUNNING
        return encode(Clock(step=self.step, t=t, running=running, t_wall=self.inbox.clock()))

    def _window(self) -> int:
        return future_window(self.sc.dt, self.settings.speed)

    def _claim(self, key: str, payload: bytes) -> bytes | None:
        """Answer a slot claim (on the bus's thread): every claim gets its own slot."""
        msg = safe_decode(payload, Control, None, self.drops)
        if msg is None or msg.command != "claim":
            return None
        token = msg.params.get("token")
        if not isinstance(token, str) or not token or msg.robot != NO_ROBOT:
            # claims with one token share one slot: a claim without its own is refused
            self.drops.count("claim", f"a claim with token {token!r} from robot {msg.robot}")
            return None
        robot = self.slots.claim(token, time.time())
        if robot is None:
            return encode(Control(command="full", params={"token": token}))
        return encode(Control(command="slot", params={"robot": robot, "token": token}))

    def _latch(self, msg: Command, now: float) -> None:
        if self.settings.mode != "lockstep":
            self.gaps.see("command", msg.robot, msg.seq, None, now)
        else:
            self.gaps.see("command", msg.robot, msg.step)
            held = self._held.get(msg.robot)
            if held is not None and msg.step == held.step:
                if msg == held:
                    return  # the same message again ([network] duplicate): nothing new
                # an agent answers each step once: another command of the step
                # held is a second sender driving the robot (two agents started
                # for one robot), whose commands would fight over its base
                self.drops.count("duplicate")
                if msg.robot not in self.duplicated:
                    self.duplicated.add(msg.robot)
                    self._event(msg.t, "duplicate_commands", robot=msg.robot, step=msg.step)
                return
        # realtime: the command takes over at the simulation time it arrived
        at = None
        if self.settings.mode == "realtime" and self.phase == RUNNING:
            at = max(0.0, (now - self.wall0) * self.settings.speed)
        if not self.physics.latch(msg, now, at):
            self.drops.count("stale")
            return
        self._held[msg.robot] = msg
        # one event per robot per burst of clamped commands; physics counts each
        if self.physics.last_clamped and msg.robot not in self._clamping:
            self._clamping.add(msg.robot)
            self._event(self.step * self.sc.dt, "command_clamped", robot=msg.robot)
        elif not self.physics.last_clamped:
            self._clamping.discard(msg.robot)
        if msg.t_sense_wall > 0.0:  # 0: the agent had no odometry to sense from
            self.latencies.add(msg.robot, now - msg.t_sense_wall, self.step * self.sc.dt)

    def _handle(self, kind: str, key: str, payload: Any, now: float) -> None:
        if kind == "alive":
            j = self.keys.robot_of(key)
            if j is None or not 0 <= j < self.n:
                return
            was_alive = self.slots.set_alive(j, bool(payload))
            if not payload and was_alive:
                # it sent nothing after its last command: no loss, whoever comes back
                self.gaps.silent("command", j, int(self.arrived_cmd[j]) + 1)
                if self._during_run():
                    self._event(self.step * self.sc.dt, "agent_lost", robot=j)

        elif kind == "leader_alive":
            was_alive, self.leader_alive = self.leader_alive, bool(payload)
            if was_alive and not payload:
                self.gaps.silent("leader", NO_ROBOT, self.leader_step + 1)
                if self._during_run():
                    self._event(self.step * self.sc.dt, "leader_lost")
        elif kind == "control":
            self._fault_reported(key, payload)
        elif kind == "cmd":
            msg = safe_decode(payload, Command, key, self.drops)
            if msg is None or not 0 <= msg.robot < self.n:
                return
            if from_future(msg.step, self.step, self._window(), self.drops):
                return
            self.arrived_cmd[msg.robot] = max(self.arrived_cmd[msg.robot], msg.step)
            self.late.discard(msg.robot)
            for m in self.net.admit("command", msg.robot, msg, msg.step, now):
                self._latch(m, now)
        elif kind == "telemetry":
            msg = safe_decode(payload, Telemetry, key, self.drops)
            if msg is None or not 0 <= msg.robot < self.n:
                return
            if from_future(msg.step, self.step, self._window(), self.drops):
                return
            i, vals = msg.robot, msg.values
            if vals.get("summary"):
                # its ints are counts: a negative or absurd one is no agent's (a
                # forged one printed 4.6e19 dropped messages); the rest is kept
                bad = [k for k, v in vals.items() if type(v) is int and not 0 <= v <= MAX_COUNT]
                if bad:
                    self.drops.count("summary", f"robot {i}: {', '.join(bad)} out of 0..2^53")
                self.summaries[i] = {k: v for k, v in vals.items() if k not in bad}
                return
            if msg.step >= self.tel_step[i]:
                self.tel_step[i] = msg.step
                self.tel_values[i] = vals
                self.latencies.telemetry(vals, i, msg.t, self.step * self.sc.dt)
        elif kind == "leader":
            msg = safe_decode(payload, LeaderState, key, self.drops)
            if msg is None or from_future(msg.step, self.step, self._window(), self.drops):
                return
            if self.settings.mode == "lockstep":
                self.gaps.see("leader", NO_ROBOT, msg.step)
            else:
                self.gaps.see("leader", NO_ROBOT, msg.seq, None, now)
            self.leader_late = False
            if msg.step >= self.leader_step:
                self.leader_step = msg.step
                self.leader[:] = (msg.x, msg.y, msg.theta)

    def _during_run(self) -> bool:
        """Before the stop: after it, every process leaving is the normal end."""
        return self.phase in (WAITING, RUNNING)

    def _fault_reported(self, key: str, payload: bytes) -> None:
        """Record a process fault its executor reports having carried out; the
        other control messages (start, stop: our own) are not for us."""
        msg = safe_decode(payload, Control, key, self.drops)
        if msg is None or msg.command != REPORT:
            return
        # the launcher's reports carry the run's token: anyone else's would record
        # a fault that did not happen
        if not token_ok(msg.params, self.run_token, self.drops):
            return
        try:
            index, f, edge, skipped = read_fault_report(msg.params, self.faults)
        except ValueError:
            self.drops.count("fault_report")
            return
        # once, and not before its step: a replayed or early report (the token
        # travels in clear) would record a fault again, or where it was not
        step = self._edge_step.get((index, edge))
        if step is None or step > self.step or (index, edge) in self._reported:
            self.drops.count("fault_report")
            return
        self._reported.add((index, edge))
        if skipped:  # reached, with nothing to carry it out on: nothing happened
            return
        kind = "fault" if edge == "begin" else "fault_end"
        self._event(self.step * self.sc.dt, kind, what=f.describe())

    # --- the run ------------------------------------------------------------------

    def _begin(self, now: float, ready: bool) -> None:
        if not ready:
            missing = sorted(self.expected - self.alive)
            self._event(0.0, "start_without", robots=missing, leader=self.leader_alive)
        self.wall0 = now + (self.settings.start_delay if self.settings.mode == "realtime" else 0.0)
        params: dict[str, Any] = {**self.settings.to_params(), "wall0": self.wall0}
        # who is there: lockstep agents wait for no robot absent (_run_state: now)
        params["alive"] = robots_mask(self.alive)
        self._start_params = params
        self.bus.publish(self.keys.control(), self._control("start", params))
        self.phase, self.phase_since = RUNNING, now
        self._event(0.0, "run_started", alive=sorted(self.alive))
        if self.settings.mode == "lockstep":
            self._publish_step(now)

    def _publish_step(self, now: float) -> None:
        """Send every robot its pose at the current step, then the clock."""
        k, t = self.step, self.step * self.sc.dt
        for i in range(self.n):
            x, y, th = self.physics.odometry(i, frozen_feed=pose_feed_cut(self.faults, t, i))
            pose = [i, k, t, now, x, y, th, 0.0, 0.0, self._odom_seq[i]]
            self.bus.publish(self._odom_keys[i], encode_fields(Pose, pose))
            self._odom_seq[i] += 1
        self.bus.publish(self.keys.clock(), encode(Clock(step=k, t=t, running=True)))
        self.step_since = now

    def _unreported(self, k: int) -> list[str]:
        """The process faults of step k whose executor has not reported them."""
        if not self.hold_faults or k in self._given_up:
            return []
        edges = sorted(edge for edge, step in self._edge_step.items() if step == k)
        return [
            f"{self.faults[n].describe()} ({e})" for n, e in edges if (n, e) not in self._reported
        ]

    def _lockstep_advance(self, now: float) -> None:
        k = self.step
        unreported = self._unreported(k)
        live = self.expected & self.alive
        pending = [i for i in live if self.arrived_cmd[i] < k and i not in self.late]
        leader_pending = self.leader_alive and self.leader_step < k and not self.leader_late
        if unreported or pending or leader_pending:
            if now - self.step_since < self.settings.step_timeout:
                # the executor acts on the status's step: it must see this one
                if unreported and self.status.due(now):
                    self._publish_status()
                return
            # one step timeout for the step, whoever it waited for
            self.step_timeouts += 1
            waited: dict[str, Any] = {"robots": sorted(pending), "leader": leader_pending}
            if unreported:
                waited["faults"] = unreported
                self._given_up.add(k)
            self._event(k * self.sc.dt, "step_timeout", **waited)
            self.late.update(pending)
            self.leader_late = self.leader_late or leader_pending
            for i in pending:  # what they did not send from here is no loss
                self.gaps.silent("command", i, k)
            if leader_pending:
                self.gaps.silent("leader", NO_ROBOT, k)
        for m in self.net.due(now, k):
            self._latch(m, now)
        self._watchdog(now)
        done = self._integrate_step()
        if self.step < self.n_steps:
            self._publish_step(now)  # the agents wait on it: bookkeeping after
        self._record_step(done, now)

    def tick(self, now: float) -> None:
        """Realtime: physics up to the simulation time of `now`, then odometry.

        Simulation time follows the wall clock (t = (now − wall0)·speed); a
        tick that comes late integrates the steps it missed with the commands
        then latched, as a robot base does between two control updates.
        """
        if self.phase != RUNNING or now < self.wall0:
            return
        for m in self.net.due(now, 0):
            self._latch(m, now)
        target = min(
            self.n_steps, int((now - self.wall0) * self.settings.speed / self.sc.dt + 1e-6)
        )
        # every agent waits on this tick's odometry: the newest step's record
        # (collisions, recorder, live view) is kept until it is out
        done: _StepDone | None = None
        while self.step < target and self.phase == RUNNING:
            if done is not None:
                self._record_step(done, now)
            self._watchdog(now)
            done = self._integrate_step()
        if done is not None and self.step < self.n_steps:
            self._publish_odometry(now)
        if done is not None:
            self._record_step(done, now)
        if self.phase == RUNNING:
            # the watchdog zeroes held commands, never a pose: it can wait too
            self._watchdog(now)
        # step k is integrated at the next tick, once the commands answering this
        # odometry have had the step to arrive in (Physics: each from its arrival)

    def _publish_odometry(self, now: float) -> None:
        """Realtime: every robot's pose at the current step (its feed not cut), then the clock."""
        k = self.step
        t = k * self.sc.dt
        keys = self._odom_keys
        publish = self.bus.publish
        for i, (x, y, th) in enumerate(self.physics.pose.tolist()):
            if self.faults and pose_feed_cut(self.faults, t, i):
                continue  # the feed to this robot is cut: it hears nothing
            seq = self._odom_seq
            publish(keys[i], encode_fields(Pose, [i, k, t, now, x, y, th, 0.0, 0.0, seq[i]]))
            seq[i] += 1
        publish(self.keys.clock(), encode(Clock(step=k, t=t, running=True)))

    def _watchdog(self, now: float) -> None:
        """The base's watchdog: a robot whose held command is stale stops."""
        ph = self.physics
        stale, stopped = self.watchdog.check(self.step, now, ph.cmd_step, ph.cmd_wall)
        for i in stopped:
            self._event(self.step * self.sc.dt, "watchdog_stop", robot=i)
        ph.stop(stale)

    def _integrate_step(self) -> _StepDone:
        """Integrate step k to k+1; what step k's record needs is returned, for
        _record_step once the new odometry is out."""
        k, t, ph = self.step, self.step * self.sc.dt, self.physics
        at = t if self.settings.mode == "realtime" else None
        cmd = ph.step_cmd(at)
        # integrate() binds a new pose array and nothing latches or stops a robot
        # before the record (tick, _lockstep_advance): these stay step k's values;
        # only the held commands change in integrate (take_over)
        done = _StepDone(k, t, ph.pose, ph.desired, ph.frozen, cmd, ph.cmd.copy())
        ph.integrate(at)
        self.step = k + 1
        return done

    def _record_step(self, done: _StepDone, now: float) -> None:
        """Step k's collisions, fault edges, live view and recording; the end of the run."""
        k, t = done.step, done.t
        for c in self.contacts.check(done.pose):
            self._event(t, "collision", robot=c.robot, other=c.other, distance=c.distance)
        for at, kind, what in fault_edges(self.faults, k, self.sc.dt):
            self._event(at, kind, what=what)
        self.view.frame(
            k, done.pose, done.desired, done.frozen, done.held, self.leader, self.tel_values
        )
        cmd = done.cmd
        self.recorder.append(
            t, done.pose, done.desired, cmd[:, 0], cmd[:, 1], done.frozen, self.leader
        )
        # the last step's status always: a watcher's figures are then the run's end's
        if self.status.due(now) or self.step >= self.n_steps:
            self._publish_status()
        if self.step >= self.n_steps:
            self.bus.publish(
                self.keys.clock(),
                encode(Clock(step=self.step, t=self.step * self.sc.dt, running=False)),
            )
            self.bus.publish(self.keys.control(), self._control("stop"))
            self.phase, self.phase_since = DRAINING, now

    def _event(self, t: float, kind: str, **data: Any) -> None:
        """Record an event, and show it in the live view."""
        self.recorder.event(t, kind, **data)
        self.view.event(t, kind, data)

    def _publish_status(self) -> None:
        params = figures(
            step=self.step,
            n_steps=self.n_steps,
            dt=self.sc.dt,
            collisions=self.collisions,
            min_distance=self.min_distance,
            leader=self.leader,
            displacements=self.sc.displacements,
            pose=self.physics.pose,
            alive=len(self.alive),
        )
        params = {k: fitted(v) for k, v in params.items()}  # a forged leader's 1e12 error
        self.bus.publish(self.keys.status(), self._control("status", params))

    # --- results ------------------------------------------------------------------

    def latency(self) -> dict[str, Any]:
        lat = self.latencies.report(
            self.summaries,
            mode=self.settings.mode,
            speed=self.settings.speed,
            settings=self.settings.to_params(),
            dropped=self.drops.snapshot(),
            step_timeouts=self.step_timeouts,
            watchdog_stops=self.watchdog_stops,
        )
        # what worldsim bounded, and what every receiver counted lost (step gaps)
        lat["commands_clamped"] = self.physics.clamped
        b = self.physics.bounds
        lat["command_bounds"] = {"v_max": b.v_max, "w_max": b.w_max}
        lat["worldsim_ring_overflow"] = int(getattr(self.bus, "ring_overflow", 0))
        # lockstep counts step gaps, realtime the senders' seq gaps (SeqGaps)
        mine = lat["worldsim_lost"] = {
            "total": self.gaps.total(),
            "per_kind": self.gaps.per_kind(),
            "per_link": self.gaps.per_link("world"),
        }
        # every receiver's, summed: in all, per kind, and every link with a loss
        lost_total: int = mine["total"]
        per_kind: dict[str, int] = dict(mine["per_kind"])
        links: dict[str, int] = dict(mine["per_link"])
        for i, a in lat["agents"].items():
            s = self.summaries.get(int(i), {})
            a["lost"] = lost = agent_losses(i, s)  # no summary, or an outside agent's: None
            a["drops"] = {k[len("drop_") :]: v for k, v in s.items() if k.startswith("drop_")}
            # poses per second of simulation, over the run (docs/reckoning.md)
            sent, span = a.get("poses_sent"), self.step * self.sc.dt
            a["poses_per_s"] = sent / span if isinstance(sent, int) and span > 0 else None
            if lost is not None:
                lost_total += lost["total"]
                for kind, n in lost["per_kind"].items():
                    per_kind[kind] = per_kind.get(kind, 0) + n
                links.update(lost["per_link"])
        lat["lost_total"] = lost_total
        lat["lost_per_kind"] = dict(sorted(per_kind.items()))
        lat["lost_per_link"] = {k: n for k, n in sorted(links.items()) if n > 0}
        return lat

    def _finish(self, now: float) -> None:
        self._event(self.step * self.sc.dt, "run_finished", collisions=self.collisions)
        self.recorder.close()
        self.view.close()
        if isinstance(self.gaps, SeqGaps):
            self.gaps.settle(now)  # what may still be on its way is no loss
        lat = self.latency()
        write_json(self.out / "latency.json", lat)
        dropped = dropped_summary(lat)
        if dropped:  # where a user reads the run: its log too, not only latency.json
            _log.info("%s", dropped)
        if self.recorder.samples == 0:
            self.metrics = {"samples": 0, "error": "the run ended before its first step"}
            write_json(self.out / "metrics.json", self.metrics)
            self.phase = DONE
            return
        tr, _ = load_record(self.out)
        extra = {
            "mode": self.settings.mode,
            "sense_act_ms_p99": lat["sense_act_ms"]["p99"],
            "step_timeouts": self.step_timeouts,
            "watchdog_stops": self.watchdog_stops,
            "dropped_messages": self.drops.total
            + sum(a["dropped_messages"] or 0 for a in lat["agents"].values()),
            "in_range_unheard": lat["in_range_unheard_total"],
            # lockstep is reproducible only if no step had to go on without someone
            "deterministic": self.settings.mode == "lockstep"
            and self.step_timeouts == 0
            and not self.duplicated
            and not any(s.get("waits_timed_out") for s in self.summaries.values()),
            "duplicated_robots": sorted(self.duplicated),
            "lost_messages": lat["lost_total"],
            "lost_per_kind": lat["lost_per_kind"],
            "lost_per_link": lat["lost_per_link"],
            "commands_clamped": lat["commands_clamped"],
        }
        _hold_first_heard(tr.leader, tr.desired)
        series = self.latencies.pose_series(self.summaries, self.step * self.sc.dt)
        self.metrics = write_results(
            self.out, tr, self.sc, extra_metrics=extra, report=self.report, pose_series=series
        )
        self.phase = DONE


def agent_losses(robot: str, summary: Mapping[str, Any]) -> dict[str, Any] | None:
    """An agent's losses from its summary's lost_* values, as worldsim's:
    total, per_kind and per_link (link_name's names; the summary holds the
    worst links, as many as fit). None where it counted none (no summary)."""
    # counts only (type int: worldsim bounded them on arrival); a forged
    # summary's string or float must not stop the run's end
    lost = {
        k[len("lost_") :]: v for k, v in summary.items() if k.startswith("lost_") and type(v) is int
    }
    if not lost:
        return None
    out: dict[str, Any] = {"total": lost.pop("total", 0), "per_kind": {}, "per_link": {}}
    for key, n in sorted(lost.items()):
        kind, _, sender = key.partition("_from_")
        if sender:
            out["per_link"][link_name(kind, sender, robot)] = n
        else:
            out["per_kind"][kind] = n
    return out


def _hold_first_heard(*series: np.ndarray) -> None:
    """In place: rows recorded before the first value was heard (NaN: in realtime
    worldsim records t = 0 before the leader's and the agents' first messages)
    take the first value heard, as trajectory.npz documents (README)."""
    for a in series:
        for c in np.ndindex(a.shape[1:]):
            col = a[(slice(None), *c)]  # a view: filled in place
            heard = np.flatnonzero(~np.isnan(col))
            if heard.size and heard[0] > 0:
                col[: heard[0]] = col[heard[0]]
