"""One robot's agent: the paper's control law for robot i, on its own clock.

It hears its own measured pose (odom), the leader's state and its
neighbours' published poses, never the world's ground truth of others. It
republishes its pose for the neighbours, computes the control with
`zenform.law.control`'s scalar path (the reference simulator's equations for
one robot, bit for bit) and sends its command to worldsim. Assumption 2's
freeze/refresh clock and φ(t) run on the agent's own simulation clock.

A neighbour that falls silent is kept where it was last heard of: a robot
that stopped answering is still a body in the world (liveliness loss is
noted, never used to forget it).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from zenform.config.scenario import Scenario
from zenform.config.settings import RunSettings, accept_start, agent_control_rate
from zenform.experiments.faults import partitioned, robots_of_mask
from zenform.experiments.netfilter import NetFilter
from zenform.law.control import Body1, FreezeState1, control_step1, repulsion1
from zenform.law.kinematics import BaseBounds, FloatArray
from zenform.law.reckoning import (
    UNHEARD,
    LawPredictor,
    Sample,
    arc_pose,
    estimate,
    horizon,
    near,
    own_pose,
    should_send,
)
from zenform.law.simulate import law_model
from zenform.nodes.clocksync import ClockOffset, measure
from zenform.nodes.inbox import Inbox, Subscriptions
from zenform.nodes.interest import Cell, interest_of
from zenform.outputs.histogram import Histogram
from zenform.transport.base import Bus
from zenform.transport.wire import (
    NO_ROBOT,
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
    WireError,
    decode,
    encode,
    encode_fields,
    from_future,
    future_window,
    safe_decode,
    sender_name,
    token_ok,
    wire_values,
)

_log = logging.getLogger(__name__)
SUMMARY_ITEMS = 64  # wire.MAX_TELEMETRY_ITEMS: the summary's per-link entries fill what is left
FOLLOW_QUANTUM = 0.05  # m: re-choose the subscribed cells after moving this far
_Q2 = FOLLOW_QUANTUM**2


@dataclass
class _Heard:
    """The latest message of one kind, with the wall time it arrived."""

    msg: Any
    recv_wall: float


@dataclass
class AgentStats:
    """What the agent measures about its own inputs."""

    pose_age_wall: Histogram = field(default_factory=Histogram)  # s, neighbour pose age when used
    pose_age_sim: Histogram = field(default_factory=Histogram)  # s of simulation time
    computes: int = 0
    ticks: int = 0
    missed_deadlines: int = 0  # filled by the serve loop (runloop.LoopStats fields)
    max_lateness: float = 0.0
    waits_timed_out: int = 0
    # a neighbour first heard (or heard again after a gap) already within R of
    # this robot: the spatial interest heard it too late (docs/interest.md)
    in_range_unheard: int = 0
    redeclares: int = 0  # cell subscriptions changed as the robot moved
    poses_sent: int = 0  # own poses published (send-on-delta sends fewer)
    liveliness_lost: dict[int, float] = field(default_factory=dict)  # robot → sim time


class AgentNode:
    """Robot `robot`'s agent. Call `start()` once, then `poll(now)` (and
    `tick(now)` in realtime) from the node's thread."""

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        sc: Scenario,
        robot: int,
        settings: RunSettings,
        viz: Any = None,
        run_token: str | None = None,
    ) -> None:
        if not 0 <= robot < sc.n_robots:
            raise ValueError(f"robot {robot}: expected an id in 0..{sc.n_robots - 1}")
        self.bus, self.keys, self.sc, self.i, self.settings = bus, keys, sc, robot, settings
        self.drops = DropCounter()
        self.inbox = Inbox(drops=self.drops)  # a flood overflows it: counted
        self.subs = Subscriptions(bus)
        self.run_token = run_token  # control messages without it are dropped (wire.py)
        self.start_step = 0  # worldsim's step when the start was sent (a late joiner's clock)
        self.gaps = GapCounter()  # lockstep: odometry, poses, leader states lost
        # realtime's, from the senders' seq
        self.seqs = SeqGaps(sc.dt, sc.network.likely_hold(("own_pose", "neighbour_pose", "leader")))
        self.stats = AgentStats()
        self.odom: _Heard | None = None
        self.leader: _Heard | None = None
        self.neighbours: dict[int, _Heard] = {}
        self.dead: set[int] = set()
        self.obstacles: FloatArray | None = None  # (M, 4) x, y, r, R
        self.freeze = FreezeState1()  # Assumption 2, scalar (control.py's n = 1 path)
        self.started = False
        self.stopped = False
        self.wall0 = 0.0  # wall time of simulation t = 0 (realtime)
        self.next_step = 0  # lockstep: the step to compute next
        self.wait_since: float | None = None
        # worldsim's wall clock minus ours: wall0 and every stamp are on worldsim's
        self.offset = ClockOffset()
        # neighbour ids → their (r, R), and the obstacles as bodies (x, y, r, R)
        self._pairs_cache: tuple[tuple[int, ...], list[tuple[float, float]], list[Body1]] | None = (
            None
        )
        self._disp = (float(sc.displacements[robot, 0]), float(sc.displacements[robot, 1]))
        self._pose_dirty = False
        self._pose_sent = -1
        self.viz = viz  # optional zenform.outputs.rerun_log.RerunLogger of this agent's own view
        self.telemetry_every = max(1, round(0.05 / sc.dt))  # 20 Hz of sim time
        self.clock = sc.runtime.clock(robot)
        self.net = NetFilter(sc, robot, settings.mode)
        # the newest step that physically arrived, before impairment: lockstep
        # waits on these, so what impairment lets through is decided the same way
        # in every run of a seed
        self.arrived_odom = -1
        self.arrived_leader = -1
        self.arrived: dict[int, int] = {}
        self.leader_alive = True
        self.last_cmd: tuple[float, float] = (0.0, 0.0)
        # the reference the last command tracked (held or live): a held command
        # means the same (0, 0, 0 before the first, as the command (0, 0) itself)
        self.last_ref: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.faults = sc.faults
        self._inputs: dict[str, Any] = {}  # the input subscriptions by kind
        self._inputs_deferred = False
        self.grid = interest_of(sc)  # None: hear every robot
        # [agent]: dead reckoning and send-on-delta (docs/reckoning.md)
        self.sense = sc.agent
        self._reach = max(float(R) for R in sc.range)  # publish_near: the largest APF range
        self._published: Sample | None = None  # the last pose this agent sent
        # predict = "law": this agent's copy of the formation, stepped by the law
        # and corrected by the poses heard; the robots placed in it from the start
        self._law = LawPredictor(law_model(sc), self._law_cap() + 2) if self.sense.law else None
        self._placed: set[int] = set()
        # lockstep, send-on-delta: each neighbour's pose before its newest, for a
        # step whose own poses may or may not be in yet (zenform.law.reckoning.usable)
        self._prev: dict[int, Pose] = {}
        # realtime: compute on each new odometry (as robot controllers do) or on
        # the agent's own timer; the freeze/refresh clock is the agent's either way
        self.on_odom = sc.runtime.trigger == "odom"
        self._odom_done = -1  # the newest odometry step computed from (odom trigger)
        self._gather: tuple[int, float] | None = None  # (odometry step, wall deadline)
        self._cells: dict[Cell, Any] = {}  # the grid cells subscribed to, by cell
        # when each was subscribed, on worldsim's clock: a pose stamped before was
        # sent before we heard the cell (held by the network), so its seq says nothing
        self._cell_since: dict[Cell, float] = {}
        self._pumped_at = 0.0  # the wall time of the poll whose pump() is running
        self._left_out_said = False  # telemetry beyond the wire's bounds logged (_telemetry)
        # (arrival, future window, current step) of the inputs being taken in
        self._step_ctx: tuple[float, int, int] | None = None
        self._followed: tuple[float, float] | None = None  # where the cells were chosen
        self._hist: dict[int, dict[int, tuple[float, float]]] = {}  # lockstep: j → step → x, y
        self._own: dict[int, tuple[float, float]] = {}  # lockstep: step → our x, y (odometry)
        # lockstep: the robots (and leader) a wait timed out on, not waited for
        # again until heard: a stopped neighbour costs one step timeout, not one a step
        self._late: set[int] = set()
        self._leader_late = False
        # lockstep: the robots alive as worldsim's start said (None: it did not say)
        self._present: frozenset[int] | None = None
        # what follows from the settings alone, taken once per settings (start
        # replaces them): the control rate and the future window, asked for on
        # every tick and message (settings.py walks the per-robot table)
        self._per_settings: tuple[RunSettings, float, int] | None = None
        # this agent's own keys, and its pose key per grid cell
        self._cmd_key = keys.cmd(robot)
        # what this agent published on each key so far: each message's wire seq
        self._cmd_seq = 0
        self._pose_seq: dict[str, int] = {}
        self._tel_key = keys.telemetry(robot)
        self._cell_keys: dict[Cell, str] = {}
        self._n_robots = sc.n_robots  # asked on every pose (a property of an array's shape)
        # predict_own, realtime: the commands sent, as (run time they take over, v, ω)
        self._held: list[tuple[float, float, float]] = []
        self._bounds = BaseBounds(sc.control.v_max, sc.control.w_max)  # as worldsim's bases

    # --- set-up -------------------------------------------------------------

    def start(self, obstacle_timeout: float = 1.0) -> bool:
        """Subscribe, fetch the obstacles; True once ready (then announce alive).

        Returns False if worldsim did not answer the obstacle query; call again.
        """
        if self.obstacles is None:
            replies = self.bus.query(self.keys.obstacles(), timeout=obstacle_timeout)
            for data in replies:
                try:
                    obs = decode(data, Obstacles)
                except WireError:
                    self.drops.count("obstacles")
                    continue
                self.obstacles = np.array(obs.obstacles, dtype=np.float64).reshape(-1, 4)
                break
            if self.obstacles is None:
                return False
            self.offset = measure(self.bus, self.keys, self.inbox.clock, drops=self.drops)
        # joining a run already under way (a restarted agent): take its start now
        for data in self.bus.query(self.keys.run_state(), timeout=obstacle_timeout):
            self.inbox.put("control", self.keys.control(), data)
        k = self.keys
        cb = self.inbox.callback
        self._subscribe_inputs(deferred=False)
        self.subs.add(self.bus.subscribe(k.control(), cb("control")))
        self.subs.add(self.bus.watch_liveliness(k.all_alive(), cb("alive")))
        self.subs.add(self.bus.watch_liveliness(k.leader_alive(), cb("leader_alive")))
        self.subs.add(self.bus.liveliness_token(k.alive(self.i)))
        return True

    def _subscribe_inputs(self, deferred: bool) -> None:
        """Own pose, neighbour poses, leader: as callbacks (lockstep, which
        waits on their arrival) or deferred (realtime, which reads them at its
        ticks: no wake-up per sample). A switch declares the new subscriptions
        before it closes the old ones, so nothing in between is missed."""
        k = self.keys

        def cb(kind: str, ring: int) -> Any:
            return self._pumped(kind) if ring else self.inbox.callback(kind)

        # rings of ~8 periods of samples: room for a tick or two running late
        own = 8 if deferred else 0
        # an odometry-triggered agent is woken by its odometry: a callback, never deferred
        odom_ring = 0 if self.on_odom else own
        # an odometry-triggered agent that gathers the step's neighbour poses (gather
        # > 0) is woken by each; one that acts on its odometry at once reads them
        # from rings, as the timer does
        poses = 8 * (self.sc.n_robots + 2) if deferred and not self._gathers() else 0
        new = {
            "odom": self.bus.subscribe(k.odom(self.i), cb("odom", odom_ring), deferred=odom_ring),
            "leader": self.bus.subscribe(k.leader(), cb("leader", own), deferred=own),
        }
        # all-to-all: every pose; with spatial interest the cells come from _follow,
        # and the plain keys stay for senders that publish there (outside programs)
        every = k.all_poses() if self.grid is None else k.plain_poses()
        new["pose"] = self.bus.subscribe(every, cb("pose", poses), deferred=poses)
        for name, sub in new.items():
            self.subs.add(sub)
            old = self._inputs.pop(name, None)
            if old is not None:
                old.close()
        self._inputs = new
        self._inputs_deferred = deferred
        if self.grid is not None:
            old_cells, self._cells = self._cells, {}
            self._follow(*self._position(), force=True)
            for sub in old_cells.values():
                sub.close()

    def _gathers(self) -> bool:
        """Odometry-triggered with gather > 0: the agent waits, after its odometry,
        for the step's leader state and the poses of the neighbours it expects."""
        return self.on_odom and self.settings.gather > 0

    def _pumped(self, kind: str) -> Any:
        """The callback of a deferred ring: bus.pump() runs it in this node's own
        thread (poll), so the sample is taken in at once, not queued in the inbox."""
        return lambda key, payload: self._input(kind, key, payload, self._pumped_at)

    def _position(self) -> tuple[float, float]:
        """Where this robot is, as far as it knows: its odometry, else its start pose."""
        if self.odom is not None:
            return self.odom.msg.x, self.odom.msg.y
        return float(self.sc.poses[self.i, 0]), float(self.sc.poses[self.i, 1])

    def _follow(self, x: float, y: float, force: bool = False, now: float = -math.inf) -> None:
        """Subscribe to the cells within reach of (x, y), new ones before old ones go."""
        assert self.grid is not None
        # cells cover reach + FOLLOW_QUANTUM, so moving less than the quantum since
        # the last look changes nothing that matters (a cheaper realtime tick)
        last = self._followed
        if not force and last is not None and (x - last[0]) ** 2 + (y - last[1]) ** 2 < _Q2:
            return
        self._followed = (x, y)
        want = self.grid.cells_around(x, y, FOLLOW_QUANTUM)
        if not force and want == self._cells.keys():
            return
        ring = self._inputs_deferred and not self._gathers()
        deferred = 8 * (self.sc.n_robots + 2) if ring else 0
        cb = self._pumped("pose") if deferred else self.inbox.callback("pose")
        for c in want - self._cells.keys():
            self._cells[c] = self.bus.subscribe(self.keys.cell_poses(c), cb, deferred=deferred)
            self.seqs.forget_link(c, now)  # what was sent there while we did not hear it
            self._cell_since[c] = now + self.offset.offset
        for c in self._cells.keys() - want:
            self._cells.pop(c).close()
            self._cell_since.pop(c, None)
            self.seqs.forget_link(c, now)  # what it sends there unheard from now is no loss
        self.stats.redeclares += 1

    def _cell_key(self, x: float, y: float) -> str:
        """Our pose's key under the grid cell of (x, y), made once per cell."""
        assert self.grid is not None
        cell = self.grid.cell_of(x, y)
        key = self._cell_keys.get(cell)
        if key is None:
            if len(self._cell_keys) > 4096:  # a robot that roams far: bound the cache
                self._cell_keys.clear()
            key = self._cell_keys[cell] = self.keys.cell_pose(self.i, cell)
        return key

    def close(self) -> None:
        for sub in self._cells.values():
            sub.close()
        self._cells = {}
        self.subs.close()
        if self.viz is not None:
            self.viz.close()

    # --- input ----------------------------------------------------------------

    def poll(self, now: float) -> None:
        """Handle everything that arrived; in lockstep, compute when ready."""
        # the deferred inputs (realtime), stamped as arriving now: pump() hands each
        # to _input in this thread, without the inbox (_pumped)
        self._pumped_at = now
        self.bus.pump()
        for kind, key, payload, arrival in self.inbox.drain():
            self._handle(kind, key, payload, arrival)
        lockstep = self.settings.mode == "lockstep"
        if lockstep and self.arrived_odom >= 0:
            self._deliver(self.net.due(now, self.arrived_odom), now)
        elif not lockstep:
            self._deliver(self.net.due(now, 0), now)
        # our localisation, shared with the neighbours: in lockstep one pose per
        # step as soon as that step's odometry arrives (the neighbours wait on it),
        # in realtime the latest one at each tick
        step = self.arrived_odom if lockstep else (self.odom.msg.step if self.odom else -1)
        if step >= 0 and (step > self._pose_sent or self._pose_dirty):
            self._pose_dirty = False
            self._pose_sent = step
            # before any odometry got through, the robot knows where it was placed
            x, y, th = (
                (self.odom.msg.x, self.odom.msg.y, self.odom.msg.theta)
                if self.odom is not None
                else tuple(float(c) for c in self.sc.poses[self.i])
            )
            t = step * self.sc.dt
            sense = self.sense
            fresh = self._published is None or t > self._published.t  # not a step resent
            if (fresh and self._near(step, x, y, t)) or should_send(
                self._published,
                x,
                y,
                t,
                delta=sense.publish_delta,
                heartbeat=sense.heartbeat,
                predict=sense.dead_reckoning,
            ):
                v, w = self.last_cmd  # what the robot is driving: for dead reckoning
                off = self.offset.offset  # stamps on worldsim's clock (clocksync)
                self._published = Sample(x, y, th, t, v, w)
                self.stats.poses_sent += 1
                key = self.keys.pose(self.i) if self.grid is None else self._cell_key(x, y)
                # packed from the field values (wire order): no message object per tick
                seq = self._pose_seq.get(key, 0)
                out = [self.i, step, t, now + off, x, y, th, v, w, seq]
                self.bus.publish(key, encode_fields(Pose, out))
                self._pose_seq[key] = seq + 1
        if self.settings.mode == "lockstep" and self.started and not self.stopped:
            self._lockstep_ready(now)
        elif self.on_odom and self.started and not self.stopped:
            self._odom_ready(now)

    def _handle(self, kind: str, key: str, payload: Any, now: float) -> None:
        if kind == "alive":
            j = self.keys.robot_of(key)
            if j is None or j == self.i:
                return
            if payload:
                self.dead.discard(j)
            else:
                self.dead.add(j)
                self.stats.liveliness_lost[j] = self._sim_time(now)
                # it sent nothing after its last pose: no loss, whoever comes back
                self.gaps.silent("pose", j, self.arrived.get(j, -1) + 1)
                self.seqs.silent("pose", j, 0)
            return
        if kind == "leader_alive":
            if self.leader_alive and not payload:
                self.gaps.silent("leader", NO_ROBOT, self.arrived_leader + 1)
                self.seqs.silent("leader", NO_ROBOT, 0)
            self.leader_alive = bool(payload)
            return
        if kind in ("odom", "pose", "leader"):
            self._input(kind, key, payload, now)
        elif kind == "control":
            self._control(key, payload, now)

    def _current_step(self, now: float) -> int:
        """This agent's own idea of the run's step, for the future window."""
        if self.settings.mode == "lockstep" or not self.started:
            return max(self.arrived_odom, self.start_step)
        return max(self.start_step, int(self._run_time(now) / self.sc.dt))

    def _input(self, kind: str, key: str, payload: Any, now: float) -> None:
        """Own odometry, a neighbour's pose or the leader's state."""
        ctx = self._step_ctx
        # all of one pump share their arrival time; _control and a newer odometry
        # step (which _current_step reads in lockstep and before the start) clear it
        if ctx is None or ctx[0] != now:
            ctx = self._step_ctx = (
                now,
                self._settled()[2],
                self._current_step(now),
            )
        _, window, current = ctx
        if kind == "odom":
            msg = safe_decode(payload, Pose, key, self.drops)
            if msg is None or from_future(msg.step, current, window, self.drops):
                return
            if msg.step > self.arrived_odom:
                self.arrived_odom = msg.step
                self._step_ctx = None  # lockstep and before the start, the step follows it
            if self.grid is not None and self.settings.mode == "lockstep":
                # where worldsim put us, on arrival: also the steps it skipped us on
                self._own[msg.step] = (msg.x, msg.y)
                for s in [s for s in self._own if s < msg.step - 2]:
                    del self._own[s]
            self._deliver(self.net.admit("own_pose", None, ("odom", msg), msg.step, now), now)
        elif kind == "pose":
            j = self.keys.robot_of(key)
            if j == self.i:
                return
            msg = safe_decode(payload, Pose, key, self.drops)
            if msg is None or from_future(msg.step, current, window, self.drops):
                return
            if not 0 <= msg.robot < self._n_robots:
                self.drops.count("unknown_robot")
                return
            before = self.arrived.get(msg.robot, -1)
            self.arrived[msg.robot] = max(before, msg.step)
            self._late.discard(msg.robot)
            if self.faults:
                lockstep = self.settings.mode == "lockstep"
                t = msg.step * self.sc.dt if lockstep else self._run_time(now)
                if partitioned(self.faults, t, self.i, msg.robot):
                    self.drops.count("partition")  # the scripted partition: not heard
                    return
            if self.grid is not None and self.settings.mode == "lockstep":
                if 0 <= before < msg.step - 1:
                    # routed here again after steps it was out of reach: lockstep
                    # loses nothing in transport, so the gap is no loss
                    self.gaps.resumes("pose", msg.robot, msg.step)
                # where it was heard, on arrival: the lockstep wait set follows what
                # arrived (the same in every run), not what impairment let through
                h = self._hist.setdefault(msg.robot, {})
                h[msg.step] = (msg.x, msg.y)
                for s in [s for s in h if s < msg.step - 2]:
                    del h[s]
            item = ("pose", msg)
            self._deliver(self.net.admit("neighbour_pose", msg.robot, item, msg.step, now), now)
        elif kind == "leader":
            msg = safe_decode(payload, LeaderState, key, self.drops)
            if msg is None or from_future(msg.step, current, window, self.drops):
                return
            self.arrived_leader = max(self.arrived_leader, msg.step)
            self._leader_late = False
            self._deliver(self.net.admit("leader", None, ("leader", msg), msg.step, now), now)

    def _control(self, key: str, payload: Any, now: float) -> None:
        """worldsim's start / stop; a message without the run token is not worldsim's."""
        self._step_ctx = None
        msg = safe_decode(payload, Control, key, self.drops)
        if msg is None or not token_ok(msg.params, self.run_token, self.drops):
            return
        if msg.command == "start":
            accepted = (self.settings, self.wall0) if self.started else None
            # wall0 is judged by the clock this agent runs on (poll's now), which
            # a test may hand it apart from the inbox's arrival stamps
            start = accept_start(
                msg.params, f"agent {self.i}", self.drops, self._pumped_at, accepted
            )
            if start is None:
                return
            (self.settings, self.wall0), self.started = start, True
            self.seqs.max_rate = self.seqs.rate(self.settings.speed)
            self.start_step = max(self.start_step, msg.step)
            # the robots alive at the start (or now, for one joining late): a robot
            # that was not there is never waited for (it would cost every step a step
            # timeout); one that leaves later is in self.dead
            self._present = robots_of_mask(msg.params.get("alive"))
            self.net.mode = self.settings.mode
            # realtime: inputs wait in rings for the tick, impaired or not (an
            # impaired one's hold then counts from that tick: README, "Latency")
            realtime = self.settings.mode == "realtime"
            if realtime and not self._inputs_deferred:
                self._subscribe_inputs(deferred=True)
                if not self.on_odom:  # its poses wait in rings for its ticks
                    self.net.slack = 0.5 * self.control_period()
        elif msg.command == "stop":
            self._stop(now)

    def _deliver(self, items: list[tuple[str, Any]], now: float) -> None:
        """Take in messages the (impaired) network has delivered; never step back."""
        lockstep = self.settings.mode == "lockstep"
        for kind, msg in items:
            # one message per step and sender: a gap is a loss (send-on-delta
            # poses skip steps by design)
            sender = NO_ROBOT if kind != "pose" else msg.robot
            if not lockstep:  # numbered by its sender per key: a pose's is its cell's
                cell = self.grid.cell_of(msg.x, msg.y) if kind == "pose" and self.grid else None
                # of a cell we hear now, sent since we hear it
                if cell is None or msg.t_wall >= self._cell_since.get(cell, math.inf):
                    self.seqs.see(kind, sender, msg.seq, cell, now)
            elif not (kind == "pose" and self.sense.on_delta):
                self.gaps.see(kind, sender, msg.step)
            if kind == "odom":
                if self.odom is None or msg.step >= self.odom.msg.step:
                    self.odom = _Heard(msg, now)
                    self._pose_dirty = True
            elif kind == "pose":
                old = self.neighbours.get(msg.robot)
                if old is None or msg.step >= old.msg.step:
                    self._first_heard(msg, old)
                    self.neighbours[msg.robot] = _Heard(msg, now)
                    if old is not None and old.msg.step < msg.step:
                        self._prev[msg.robot] = old.msg
            elif kind == "leader" and (self.leader is None or msg.step >= self.leader.msg.step):
                self.leader = _Heard(msg, now)

    def _stop(self, now: float) -> None:
        if self.stopped:
            return
        self.stopped = True
        drops = self.drops.snapshot()
        if drops:  # in its own log, where a user looks first
            why = ", ".join(f"{r} {n}" for r, n in sorted(drops.items()))
            _log.info("robot %d dropped %d messages (%s)", self.i, sum(drops.values()), why)
        self.bus.publish(self.keys.telemetry(self.i), encode(self.summary(now)))

    def _telemetry(
        self, step: int, t: float, t_wall: float | None, values: dict[str, bool | int | float]
    ) -> Telemetry:
        """A telemetry message of what the wire carries of `values` (wire_values):
        a figure made absurd by what a hostile sender stamped is left out, said
        in the log, and the rest sent."""
        kept, left = wire_values(values)
        if left and not self._left_out_said:  # said once per run
            self._left_out_said = True
            what = ", ".join(left)
            _log.warning("agent %d: %s beyond the wire's bounds, left out", self.i, what)
        return Telemetry(robot=self.i, step=step, t=t, t_wall=t_wall, values=kept)

    # --- clocks -----------------------------------------------------------------

    def _sim_time(self, now: float, step: int | None = None) -> float:
        """The agent's own simulation clock: the run's time through its offset and drift.

        Lockstep: the run's time is that of the step being computed; realtime:
        wall time since the start times the speed.
        """
        if self.settings.mode == "lockstep":
            t = (step if step is not None else max(self.arrived_odom, 0)) * self.sc.dt
        else:
            t = max(0.0, (now + self.offset.offset - self.wall0) * self.settings.speed)
        return self.clock.time(t)

    def _run_time(self, now: float) -> float:
        """The run's simulation time (not the agent's own clock), realtime."""
        return max(0.0, (now + self.offset.offset - self.wall0) * self.settings.speed)

    def tick_period(self) -> float | None:
        """For the serve loop: None until started, in lockstep, and when the
        odometry triggers the control (the loop then wakes on arrivals)."""
        if not self.started or self.stopped or self.settings.mode != "realtime":
            return None
        return None if self.on_odom else self.control_period()

    def anchor(self) -> float:
        """Wall time of tick 0: the run's start, shifted by the agents' phase
        (odometry-triggered: worldsim's own phase, which its odometry follows)."""
        wall0 = self.wall0 - self.offset.offset  # on our own clock
        if self.on_odom:
            return wall0
        s = self.settings
        phase = s.agent_phase + s.agent_spread * self.i / max(1, self.sc.n_robots)
        return wall0 + phase * self.control_period()

    def control_period(self) -> float:
        """Wall seconds between two control ticks in realtime."""
        return 1.0 / (self.rate() * self.settings.speed)

    def rate(self) -> float:
        """Control rate, Hz of simulation time: this agent's, the run's, or 1/dt."""
        return self._settled()[1]

    def _settled(self) -> tuple[RunSettings, float, int]:
        """(settings, control rate, future window), computed again only when
        the settings object changes."""
        c = self._per_settings
        if c is None or c[0] is not self.settings:
            s = self.settings
            rate = agent_control_rate(self.sc, s, self.i)
            c = self._per_settings = (s, rate, future_window(self.sc.dt, s.speed))
        return c

    # --- control ----------------------------------------------------------------

    def _lockstep_ready(self, now: float) -> None:
        if self.arrived_odom < self.next_step:
            self.wait_since = None
            return
        k = self.arrived_odom  # a step worldsim skipped (timed out on us) is not replayed
        if self.wait_since is None:
            self.wait_since = now
        have_leader = not self.leader_alive or self._leader_late or self.arrived_leader >= k
        waited = self._wait_set(k)
        late = self._late
        missing = [j for j in waited if self.arrived.get(j, -1) < k and j not in late]
        if not have_leader or missing:
            if now - self.wait_since < self.settings.step_timeout:
                return
            self.stats.waits_timed_out += 1
            late.update(missing)
            self._leader_late = self._leader_late or not have_leader
            for j in missing:  # what they did not send from here is no loss
                self.gaps.silent("pose", j, k)
            if not have_leader:
                self.gaps.silent("leader", NO_ROBOT, k)
        self._deliver(self.net.due(now, k), now)
        if self.grid is not None:
            # the bodies of step k are exactly the robots waited for (and the dead,
            # kept where they stopped): the same in every run of a seed
            keep = set(waited) | self.dead | late  # a silent one stays where it was heard
            for j in [j for j in self.neighbours if j not in keep]:
                del self.neighbours[j]
        every = max(1, round(1.0 / (self.rate() * self.sc.dt)))
        if self.odom is None or self.leader is None or (k % every and self.stats.computes):
            self._hold(k, now)  # nothing to act on yet, or between two control updates
        else:
            self.compute(k, self._sim_time(now, k), now)
        self.next_step = k + 1
        self.wait_since = None

    def _wait_set(self, k: int) -> list[int]:
        """The robots whose step-k pose lockstep waits for.

        All-to-all: every live robot. With spatial interest: the live robots
        heard at step k − 1 within `wait` of this robot's step k − 1 pose (at
        step 0: the scenario's start poses). Decided only from what was heard,
        so the same in every run of a seed (docs/interest.md)."""
        if self.sense.on_delta:
            return []  # a pose may never come this step: nobody waits for one
        present = self._present
        others = [
            j
            for j in range(self.sc.n_robots)
            if j != self.i and j not in self.dead and (present is None or j in present)
        ]
        if self.grid is None:
            return others
        if k == 0:
            pts = {j: (float(self.sc.poses[j, 0]), float(self.sc.poses[j, 1])) for j in others}
            me = float(self.sc.poses[self.i, 0]), float(self.sc.poses[self.i, 1])
        else:
            # our step k − 1 odometry, whether we computed that step or worldsim
            # skipped it (timed out on us): then only a robot that joined late
            # knows nothing of step k − 1 and waits for all
            if k - 1 not in self._own:
                return others
            me = self._own[k - 1]
            pts = {j: self._hist[j][k - 1] for j in others if k - 1 in self._hist.get(j, {})}
        w2 = self.grid.wait**2
        return [j for j, (x, y) in pts.items() if (x - me[0]) ** 2 + (y - me[1]) ** 2 < w2]

    def _first_heard(self, msg: Pose, old: _Heard | None) -> None:
        """Count a neighbour heard for the first time (never before, or after this
        agent forgot it as gone) that is already within R of us: a robot in
        range whose pose the agent had not heard. A late pose of a neighbour it
        knows is staleness, which the pose ages measure, not this; so is a
        neighbour's first pose of the run, held by the network (docs/interest.md)."""
        if self.grid is None or self.odom is None or old is not None:
            return
        o = self.odom.msg
        r = float(self.sc.range[self.i])
        # a pose the network held (up to grid.hold) is that much older than ours
        slack = 2.0 / self.rate() + self.grid.hold
        if msg.t <= slack:
            # sent at the run's start: under a delay the agent hears nobody until
            # then, with interest or without, and a neighbour that started near
            # may be within R by the time it is first heard
            return
        if (msg.x - o.x) ** 2 + (msg.y - o.y) ** 2 < r * r and abs(msg.t - o.t) <= slack:
            self.stats.in_range_unheard += 1

    def _forget_far(self, t: float) -> None:
        """Realtime, spatial interest: a live neighbour not heard for two control
        periods whose last pose is beyond `wait` has left our cells; forget it
        (a dead one stays where it stopped, a body to avoid)."""
        assert self.grid is not None and self.odom is not None
        o, w2, gap = self.odom.msg, self.grid.wait**2, 2.0 / self.rate() + self.grid.hold
        for j in list(self.neighbours):
            p = self.neighbours[j].msg
            far = (p.x - o.x) ** 2 + (p.y - o.y) ** 2 >= w2
            if j not in self.dead and far and t - p.t > gap:
                del self.neighbours[j]

    def _before_command(self, step: int, now: float = -math.inf) -> None:
        """With spatial interest, follow our own position BEFORE the command goes:
        in lockstep, worldsim publishes step k + 1 only after every command of
        step k, so the cells declared here are in place (one router, in-order
        links) before any neighbour sends its step k + 1 pose."""
        if self.grid is None or self.odom is None:
            return
        o = self.odom.msg
        self._follow(o.x, o.y, now=now)

    def _hold(self, step: int, now: float) -> None:
        """Re-send the last command for this step (zero-order hold at the agent)."""
        self._send_command(step, step * self.sc.dt, now)

    def _send_command(self, step: int, t: float, now: float) -> None:
        """Publish last_cmd for `step`, with the reference it tracks (last_ref)
        and the odometry it was computed from; packed from the fields in wire
        order, without a message object (it runs at every tick)."""
        o = self.odom.msg if self.odom is not None else None
        sensed = o.t_wall if o is not None and o.t_wall is not None else 0.0
        v, w = self.last_cmd
        cmd = [self.i, step, t, now + self.offset.offset, v, w, sensed, *self.last_ref]
        cmd += (self.freeze.frozen, self._cmd_seq)
        self._before_command(step, now)
        self.bus.publish(self._cmd_key, encode_fields(Command, cmd))
        self._cmd_seq += 1
        if self._carries():
            # from when it reaches the base, as the base clamps it
            self._held.append((self._acts_at(now), *self._bounds.clamp(v, w)))

    def _carries(self) -> bool:
        """predict_own in realtime (lockstep has no lag: the base waits for it)."""
        return self.sense.predict_own and self.settings.mode == "realtime"

    def _acts_at(self, now: float) -> float:
        """predict_own: the run time at which a command sent now reaches the
        base, its way there estimated by half the shortest clock round trip to
        worldsim (clocksync); 0 before one was measured."""
        return self._run_time(now) + (self.offset.error or 0.0) * self.settings.speed

    def _own_at(self, o: Pose, t_a: float) -> tuple[float, float, float]:
        """predict_own: where the base will be at t_a, when the command being
        computed takes over, from the odometry o (taken at o.t) and the commands
        it held meanwhile (docs/reckoning.md, "predict_own"). An odometry more
        than a heartbeat old (its feed cut) is taken as heard, as a neighbour's
        estimate stops after one: the agent does not drive blind on its commands."""
        held, heartbeat = self._held, self.sense.heartbeat
        # a command that took over before the odometry's stamp, or a heartbeat
        # ago, counts only if it is the newest such: the list stays that short
        cut = max(o.t, t_a - heartbeat)
        k = 0
        while k + 1 < len(held) and held[k + 1][0] <= cut:
            k += 1
        del held[:k]
        if t_a - o.t > heartbeat:
            return o.x, o.y, o.theta
        return own_pose(o.x, o.y, o.theta, o.t, held, t_a)

    def _leader_at(self, ld: LeaderState, t_a: float) -> tuple[float, float, float]:
        """predict_own: the leader's pose at t_a, the own pose's instant, along
        its arc from its state's stamp (at most one heartbeat on, as a
        neighbour's estimate): the reference and the pose the law compares
        are of one time (docs/reckoning.md, "predict_own")."""
        tau = horizon(t_a - ld.t, self.sense.heartbeat)
        return arc_pose(ld.x, ld.y, ld.theta, ld.v, ld.w, tau)

    def _odom_ready(self, now: float) -> None:
        """Realtime, odometry-triggered: compute as soon as a new odometry arrived
        (every control period's worth of steps), on the agent's own clock."""
        if self.settings.mode != "realtime" or self.odom is None or self.leader is None:
            return
        step = self.odom.msg.step
        every = max(1, round(1.0 / (self.rate() * self.sc.dt)))
        if step < self._odom_done + every:
            return
        if self._gather is None or self._gather[0] != step:
            self._gather = (step, now + self.settings.gather * self.control_period())
        late_leader = self.leader_alive and self.leader.msg.step < step
        if now < self._gather[1] and (
            late_leader or any(self.neighbours[j].msg.step < step for j in self._expected())
        ):
            return  # the leader, or a neighbour it expects, has not sent this step yet
        self._gather = None
        if self._odom_done >= 0:  # odometry we never computed from: a missed period
            self.stats.missed_deadlines += max(0, (step - self._odom_done) // every - 1)
        self._odom_done = step
        self.stats.ticks += 1
        self._compute_now(now)

    def _expected(self) -> list[int]:
        """The live neighbours whose pose of the current step an odometry-triggered
        agent waits for: those heard within the wait radius (R + margin/2)."""
        assert self.odom is not None
        if self.sense.on_delta:
            return []  # a pose may never come this step: nobody waits for one
        o = self.odom.msg
        w = self.grid.wait if self.grid is not None else float(self.sc.range.max()) + 1.0
        w2 = w * w
        return [
            j
            for j, h in self.neighbours.items()
            if j not in self.dead and (h.msg.x - o.x) ** 2 + (h.msg.y - o.y) ** 2 < w2
        ]

    def next_wake(self, now: float) -> float | None:
        """For the serve loop: seconds until the gather deadline, if gathering."""
        return None if self._gather is None else max(0.0, self._gather[1] - now)

    def tick(self, now: float) -> None:
        """Realtime: one control tick on the agent's own clock."""
        if self.on_odom:
            return  # computed in poll, on the odometry's arrival
        if not self.started or self.stopped or self.odom is None or self.leader is None:
            return
        self._compute_now(now)

    def _compute_now(self, now: float) -> None:
        t_run = self._run_time(now)
        if self.grid is not None:
            self._forget_far(t_run)
        self.compute(int(t_run / self.sc.dt + 1e-9), self.clock.time(t_run), now)

    def _pairs(self, ids: tuple[int, ...]) -> tuple[list[tuple[float, float]], list[Body1]]:
        """The bodies' constants: (r, R) of each neighbour in ids, and the obstacles
        as (x, y, r, R), in the order the reference simulator sums them."""
        if self._pairs_cache is None or self._pairs_cache[0] != ids:
            assert self.obstacles is not None
            radii = [(float(self.sc.radius[j]), float(self.sc.range[j])) for j in ids]
            obstacles = [(x, y, r, R) for x, y, r, R in self.obstacles.tolist()]
            self._pairs_cache = (ids, radii, obstacles)
        return self._pairs_cache[1], self._pairs_cache[2]

    def _near(self, step: int, x: float, y: float, t: float) -> bool:
        """publish_near: may a neighbour, as this robot believes it at t, be within
        APF range before the next pose (zenform.law.reckoning.near)?"""
        sense = self.sense
        if not (sense.publish_near and sense.on_delta):
            return False
        lockstep = self.settings.mode == "lockstep"
        heard = self._usable(step) if lockstep else self.neighbours_now()
        others = ((*self._neighbour_xy(j, p, t), p.v) for j, p in heard.items())
        v = self.last_cmd[0]
        return near(x, y, v, others, reach=self._reach, delta=sense.publish_delta, dt=self.sc.dt)

    def neighbours_now(self) -> dict[int, Pose]:
        """The newest pose heard of each neighbour."""
        return {j: h.msg for j, h in self.neighbours.items()}

    def _usable(self, step: int) -> dict[int, Pose]:
        """Lockstep with send-on-delta: each neighbour's newest pose sent before
        `step` (one of `step` itself may or may not be in: never used, so every
        run of a seed uses the same; zenform.law.reckoning.usable)."""
        out: dict[int, Pose] = {}
        for j, h in self.neighbours.items():
            p = h.msg if h.msg.step < step else self._prev.get(j)
            if p is not None and p.step < step:
                out[j] = p
        return out

    def _neighbour_xy(self, j: int, p: Pose, t_run: float) -> tuple[float, float]:
        """Where neighbour j is believed to be at the run's time t_run: its pose
        as heard, or dead-reckoned from it ([agent] predict, docs/reckoning.md)."""
        if not self.sense.dead_reckoning:
            return p.x, p.y
        s = Sample(p.x, p.y, p.theta, p.t, p.v, p.w)
        return estimate(s, t_run, True, self.sense.heartbeat)

    def _law_cap(self) -> int:
        """predict = "law": a pose older than one heartbeat (in steps) is not run
        forward; its robot has stopped speaking and is held where it spoke."""
        return max(1, round(self.sense.heartbeat / self.sc.dt))

    def _law_positions(self, step: int, heard: dict[int, Pose]) -> dict[int, tuple[float, float]]:
        """predict = "law": each other robot's position at `step`, from this
        agent's copy of the formation corrected by the poses heard
        (zenform.law.reckoning.LawPredictor, docs/reckoning.md). The copy starts
        where the scenario starts every robot at step 0, as the reference's."""
        law = self._law
        assert law is not None
        sc, n, cap = self.sc, self.sc.n_robots, self._law_cap()
        if law.step < 0:
            start = np.full((n, 3), UNHEARD)
            if step <= cap:  # from the start: every robot present where it starts
                present = self._present
                self._placed = {
                    j
                    for j in range(n)
                    if j != self.i and j not in self.dead and (present is None or j in present)
                }
                for j in (*self._placed, self.i):
                    start[j] = sc.poses[j]
                law.start(0, start, start[:, 0] != UNHEARD)
            else:  # joined late: from now, each robot where it is heard
                law.start(step, start, np.zeros(n, dtype=bool))
        fresh = []
        for j, p in heard.items():
            if j not in self.dead and step - p.step <= cap:
                fresh.append((j, p.step, p.x, p.y, p.theta))
            elif law.moving[j]:  # stopped speaking: held where it last spoke
                law.hold(j, p.x, p.y, p.theta)
        if self.odom is not None:  # our own pose, as worldsim measured it (taken at its step)
            o = self.odom.msg
            fresh.append((self.i, o.step, o.x, o.y, o.theta))
        law.heard_all(fresh)
        if step > cap:  # placed at the start but never heard: not there
            for j in [j for j in self._placed if j not in heard]:
                law.hold(j, UNHEARD, UNHEARD, 0.0)
                self._placed.discard(j)
        poses = law.advance(step).tolist()
        return {j: (poses[j][0], poses[j][1]) for j in (*heard, *self._placed)}

    def compute(self, step: int, t: float, now: float) -> None:
        """Run the control law on what is known now and send the command."""
        assert self.odom is not None and self.leader is not None and self.obstacles is not None
        o, ld = self.odom.msg, self.leader.msg
        lockstep = self.settings.mode == "lockstep"
        t_run = step * self.sc.dt if lockstep else self._run_time(now)
        heard = self._usable(step) if lockstep and self.sense.on_delta else self.neighbours_now()
        law = self._law_positions(step, heard) if self._law is not None else None
        ids = tuple(sorted(heard if law is None else law))
        radii, obstacles = self._pairs(ids)
        bodies: list[Body1] = []
        oldest = oldest_sim = None  # no neighbour pose used: no age to tell
        for j, (r, R) in zip(ids, radii, strict=True):
            if law is not None:
                bodies.append((*law[j], r, R))
                if j not in heard:
                    continue  # placed from the start poses: nothing heard, no age
            p = heard[j]
            if law is None:
                bodies.append((*self._neighbour_xy(j, p, t_run), r, R))
            age_sim = t - p.t
            self.stats.pose_age_sim.add(age_sim)
            oldest_sim = age_sim if oldest_sim is None else max(oldest_sim, age_sim)
            if p.t_wall is not None:
                age = now + self.offset.offset - p.t_wall  # both on worldsim's clock
                self.stats.pose_age_wall.add(age)
                oldest = age if oldest is None else max(oldest, age)
        bodies += obstacles
        own, leader = (o.x, o.y, o.theta), (ld.x, ld.y, ld.theta)
        if self._carries():
            t_a = self._acts_at(now)
            own = self._own_at(o, t_a)
            if self.leader_alive:  # a leader gone is held where it was last heard
                leader = self._leader_at(ld, t_a)
        # the scalar path of control.py: the same law as the reference simulator's
        # vectorised one, in plain floats (no numpy call per tick)
        g_x, g_y, inside = repulsion1(own[0], own[1], bodies)
        if not self.leader_alive:
            inside = True  # no leader: hold the reference, as if frozen
        d_x, d_y = self._disp
        live = (leader[0] + d_x, leader[1] + d_y, leader[2])  # eq 2, as simulate.live_desired
        out, self.freeze = control_step1(
            own,
            live,
            ld.v,
            ld.w,
            g_x,
            g_y,
            inside,
            self.freeze,
            t,
            self.sc.control,
        )
        v, w = out.v, out.w
        self.last_cmd = (v, w)
        self.last_ref = out.ref
        self.stats.computes += 1
        self._send_command(step, t, now)
        # the rest of the picture is a side stream, every telemetry_every-th step
        if self.stats.computes % self.telemetry_every == 1 or self.telemetry_every == 1:
            values: dict[str, bool | int | float] = {
                "E_x": out.E_x,
                "E_y": out.E_y,
                "e_theta": out.e_theta,
                "neighbours": len(ids),
                "poses_sent": self.stats.poses_sent,
            }
            # an age only where a pose was used: a 0 would pass for a fresh pose
            if oldest is not None:
                values["pose_age_ms"] = 1e3 * oldest
            if oldest_sim is not None:
                values["pose_age_sim_ms"] = 1e3 * oldest_sim
            tel = self._telemetry(step, t, now + self.offset.offset, values)
            self.bus.publish(self._tel_key, encode(tel))
            if self.viz is not None:
                self.viz.log_scalars(
                    t, self.i, {f"agent_{k}": float(v) for k, v in tel.values.items()}
                )

    def summary(self, now: float) -> Telemetry:
        """The agent's end-of-run figures, sent once on stop."""
        age = self.stats.pose_age_wall.summary()
        age_sim = self.stats.pose_age_sim.summary()
        values: dict[str, bool | int | float] = {
            "summary": True,
            "computes": self.stats.computes,
            "ticks": self.stats.ticks,
            "missed_deadlines": self.stats.missed_deadlines,
            "waits_timed_out": self.stats.waits_timed_out,
            "dropped": self.drops.total,
            "liveliness_lost": len(self.stats.liveliness_lost),
            "in_range_unheard": self.stats.in_range_unheard,
            "redeclares": self.stats.redeclares,
            "interest": self.grid is not None,
            "poses_sent": self.stats.poses_sent,
        }
        for name, h in (("pose_age_ms", age), ("pose_age_sim_ms", age_sim)):
            for q in ("p50", "p99", "max"):
                if h[q] is not None:
                    values[f"{name}_{q}"] = float(h[q])
        if self._law is not None:  # how far the poses heard were from its copy
            law = self._law
            values["law_corrections"] = law.corrections
            if law.corrections:
                values["law_correction_rms_m"] = math.sqrt(law.correction_sq / law.corrections)
                values["law_correction_max_m"] = law.correction_max
        values["ring_overflow"] = int(getattr(self.bus, "ring_overflow", 0))
        values.update(self.offset.summary())
        for reason, n in sorted(self.drops.snapshot().items()):
            values[f"drop_{reason}"] = n
        gaps = self.gaps if self.settings.mode == "lockstep" else self.seqs
        if gaps is self.seqs:
            self.seqs.settle(now)  # what may still be on its way is no loss
        values["lost_total"] = gaps.total()
        for kind, n in sorted(gaps.per_kind().items()):
            values[f"lost_{kind}"] = n
        # per link (sender → this robot), the worst first, as many as the summary holds
        links = sorted(gaps.lost.items(), key=lambda kv: (-kv[1], kv[0]))
        for (kind, j), n in links[: max(0, SUMMARY_ITEMS - len(values))]:
            values[f"lost_{kind}_from_{sender_name(kind, j)}"] = n
        step = self.odom.msg.step if self.odom else 0
        return self._telemetry(step, self._sim_time(now), None, values)


class SlotsFull(RuntimeError):
    """worldsim answered a slot claim: every robot slot of the run is taken."""


def claim_slot(bus: Bus, keys: Keys, timeout: float = 60.0, retry: float = 1.0) -> int:
    """Ask worldsim for a free robot slot (an agent started without --robot).

    Returns the robot id; raises TimeoutError when no worldsim answers, or
    SlotsFull when every slot is taken.
    """
    import time
    import uuid

    token = uuid.uuid4().hex
    claim = encode(Control(command="claim", params={"token": token}))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for data in bus.query(keys.slots(), claim, timeout=retry):
            msg = safe_decode(data, Control)
            if msg is None or msg.params.get("token") != token:
                continue
            if msg.command == "full":
                raise SlotsFull("every robot slot of the run is taken")
            robot = msg.params.get("robot")
            if msg.command == "slot" and isinstance(robot, int) and not isinstance(robot, bool):
                return robot
    raise TimeoutError(f"no worldsim answered a slot claim on {keys.slots()} in {timeout} s")
