"""worldsim: the ground truth, the clock and the recorder of a distributed run.

It integrates every robot with its latest command (zero-order hold, the same
exact integrator as the reference simulator), sends each robot its own
measured pose, serves the obstacle list, stops a robot whose commands stop
arriving (the base's watchdog), detects collisions and records everything.

Sense→act latency is measured on worldsim's own clock: from the wall time it
published the odometry a command was computed from to the wall time the
command arrived and was latched (a robot base applies a command on receipt).
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from zenform.config.scenario import Scenario, dump_scenario
from zenform.config.settings import RunSettings
from zenform.experiments.faults import pose_feed_cut
from zenform.experiments.netfilter import NetFilter
from zenform.law.kinematics import integrate_unicycle
from zenform.nodes.inbox import Inbox, Subscriptions
from zenform.outputs.histogram import Histogram
from zenform.outputs.recording import Recorder, load_record
from zenform.outputs.results import write_json, write_results
from zenform.transport.base import Bus
from zenform.transport.wire import (
    Clock,
    Command,
    Control,
    DropCounter,
    Keys,
    LeaderState,
    Obstacles,
    Pose,
    Telemetry,
    encode,
    safe_decode,
)

WAITING, RUNNING, DRAINING, DONE = "waiting", "running", "draining", "done"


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
    ) -> None:
        self.bus, self.keys, self.sc, self.settings = bus, keys, sc, settings
        self.out = Path(out)
        self.n = sc.n_robots
        self.expected = set(range(self.n)) if expected is None else set(expected)
        self.inbox = Inbox()
        self.subs = Subscriptions(bus)
        self.drops = DropCounter()
        self.recorder = Recorder(self.out, self.n)
        self.pose = np.array(sc.poses, dtype=np.float64)
        self.cmd = np.zeros((self.n, 2))
        self.cmd_step = np.full(self.n, -1, dtype=np.int64)
        self.cmd_wall = np.full(self.n, -math.inf)
        self.arrived_cmd = np.full(self.n, -1, dtype=np.int64)  # before impairment
        self.net = NetFilter(sc, "world", settings.mode)
        # lockstep's watchdog counts steps: the base stops a robot whose newest
        # usable command is older than `watchdog` seconds of simulation time
        self.watchdog_steps = max(1, math.ceil(settings.watchdog / sc.dt - 1e-9))
        self.faults = sc.faults
        self._start_msg: bytes | None = None
        # slot claiming: robot -> (claim token, wall time the reservation lapses);
        # claims are answered on Zenoh's thread, hence the lock
        self._slots_lock = threading.Lock()
        self._reserved: dict[int, tuple[str, float]] = {}
        self.slot_hold = 15.0  # s a claimed slot waits for its agent to come alive
        self._frozen_odom: dict[int, np.ndarray] = {}  # lockstep pose-feed cuts
        self.desired = np.full((self.n, 3), np.nan)
        self.frozen = np.zeros(self.n, dtype=bool)
        self.tel_step = np.full(self.n, -1, dtype=np.int64)
        self.leader = np.full(3, np.nan)
        self.leader_step = -1
        self.alive: set[int] = set()
        self.leader_alive = False
        self.summaries: dict[int, dict[str, Any]] = {}
        self.sense_act = Histogram()
        self.sense_act_robot = [Histogram() for _ in range(self.n)]
        self.step = 0
        self.n_steps = sc.n_steps
        self.phase = WAITING
        self.phase_since = -math.inf
        self.step_since = -math.inf
        self.wall0 = 0.0
        self.drain_timeout = drain_timeout
        self.report = report
        self.step_timeouts = 0
        self.watchdog_stops = 0
        self._stopped_by_watchdog = np.zeros(self.n, dtype=bool)
        self.collisions = 0
        self._in_collision = np.zeros((self.n, self.n + sc.n_obstacles), dtype=bool)
        self.min_distance = math.inf
        # collision region l < r_j; for two robots the larger radius decides (metrics.py)
        thr = np.broadcast_to(sc.body_radius()[None, :], (self.n, self.n + sc.n_obstacles)).copy()
        thr[:, : self.n] = np.maximum(sc.radius[:, None], sc.radius[None, :])
        self._collision_radius = thr
        self.metrics: dict[str, Any] = {}
        self._last_status = -math.inf
        # live view (a zenform.outputs.rerun_log.RerunLogger), every viz_period s of sim time
        self.viz = viz
        self._viz_every = max(1, round(viz_period / sc.dt))
        self.tel_values: list[dict[str, Any]] = [{} for _ in range(self.n)]

    # --- set-up -----------------------------------------------------------------

    def start(self, now: float) -> None:
        # first of all, what the recording means: a killed run can still be rebuilt
        (self.out / "scenario.toml").write_text(dump_scenario(self.sc))
        k, cb = self.keys, self.inbox.callback

        obstacles = tuple(
            (float(p[0]), float(p[1]), float(r), float(R))
            for p, r, R in zip(
                self.sc.obstacles, self.sc.obstacle_radius, self.sc.obstacle_range, strict=True
            )
        )
        reply = encode(Obstacles(step=0, t=0.0, obstacles=obstacles))
        self.subs.add(self.bus.queryable(k.obstacles(), lambda key, payload: reply))
        # a process (re)started mid-run asks how the run goes: the start message
        self.subs.add(self.bus.queryable(k.run_state(), lambda key, payload: self._start_msg))
        self.subs.add(self.bus.queryable(k.slots(), self._claim))
        # commands are stamped on arrival (sense→act); in realtime the side
        # streams wait in rings for the next tick, with no wake-up per sample
        side = 16 * self.n + 16 if self.settings.mode == "realtime" else 0
        self.subs.add(self.bus.subscribe(k.all_cmds(), cb("cmd")))
        self.subs.add(self.bus.subscribe(k.all_telemetry(), cb("telemetry"), deferred=side))
        self.subs.add(self.bus.subscribe(k.leader(), cb("leader"), deferred=side and 16))
        self.subs.add(self.bus.watch_liveliness(k.all_alive(), cb("alive")))
        self.subs.add(self.bus.watch_liveliness(k.leader_alive(), cb("leader_alive")))
        self.subs.add(self.bus.liveliness_token(k.world_alive()))
        self.phase_since = now
        if self.viz is not None:
            self.viz.log_static_world(self.sc)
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
        self._event(self.step * self.sc.dt, "run_interrupted", reason=reason)
        self.bus.publish(self.keys.control(), encode(Control(command="stop")))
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

    def _claim(self, key: str, payload: bytes) -> bytes | None:
        """Answer a slot claim: the lowest expected robot with no live agent and
        no fresh reservation; every claim gets its own slot."""
        msg = safe_decode(payload, Control, None, self.drops)
        if msg is None or msg.command != "claim":
            return None
        token = str(msg.params.get("token", ""))
        now = time.time()
        with self._slots_lock:
            for i, (tok, _) in self._reserved.items():
                if tok == token:  # a repeated claim (a retried query) gets the same slot
                    return encode(Control(command="slot", params={"robot": i, "token": token}))
            taken = self.alive | {i for i, (_, until) in self._reserved.items() if until > now}
            free = sorted(self.expected - taken)
            if not free:
                return encode(Control(command="full", params={"token": token}))
            self._reserved[free[0]] = (token, now + self.slot_hold)
        return encode(Control(command="slot", params={"robot": free[0], "token": token}))

    def _latch(self, msg: Command, now: float) -> None:
        """A command reaches the base: it holds it until the next (or the watchdog)."""
        i = msg.robot
        if msg.step < self.cmd_step[i]:
            self.drops.count("stale")
            return
        self.cmd[i] = (msg.v, msg.w)
        self.cmd_step[i] = msg.step
        self.desired[i] = (msg.ref_x, msg.ref_y, msg.ref_theta)
        self.frozen[i] = msg.frozen
        self.cmd_wall[i] = now
        if msg.t_sense_wall > 0.0:  # 0: the agent had no odometry to sense from
            lat = now - msg.t_sense_wall

            self.sense_act.add(lat)
            self.sense_act_robot[i].add(lat)

    def _handle(self, kind: str, key: str, payload: Any, now: float) -> None:
        if kind == "alive":
            j = self.keys.robot_of(key)
            if j is None or not 0 <= j < self.n:
                return
            with self._slots_lock:
                was_alive = j in self.alive
                if payload:
                    self.alive.add(j)
                    self._reserved.pop(j, None)  # the claimant arrived
                else:
                    self.alive.discard(j)
            if not payload and was_alive:
                self._event(self.step * self.sc.dt, "agent_lost", robot=j)

        elif kind == "leader_alive":
            self.leader_alive = bool(payload)
            if not payload:
                self._event(self.step * self.sc.dt, "leader_lost")
        elif kind == "cmd":
            msg = safe_decode(payload, Command, key, self.drops)
            if msg is None or not 0 <= msg.robot < self.n:
                return
            self.arrived_cmd[msg.robot] = max(self.arrived_cmd[msg.robot], msg.step)
            for m in self.net.admit("command", msg.robot, msg, msg.step, now):
                self._latch(m, now)
        elif kind == "telemetry":
            msg = safe_decode(payload, Telemetry, key, self.drops)
            if msg is None or not 0 <= msg.robot < self.n:
                return
            i, vals = msg.robot, msg.values
            if vals.get("summary"):
                self.summaries[i] = dict(vals)
                return
            if msg.step >= self.tel_step[i]:
                self.tel_step[i] = msg.step
                self.tel_values[i] = vals
        elif kind == "leader":
            msg = safe_decode(payload, LeaderState, key, self.drops)
            if msg is not None and msg.step >= self.leader_step:
                self.leader_step = msg.step
                self.leader[:] = (msg.x, msg.y, msg.theta)

    # --- the run ------------------------------------------------------------------

    def _begin(self, now: float, ready: bool) -> None:
        if not ready:
            missing = sorted(self.expected - self.alive)
            self._event(0.0, "start_without", robots=missing, leader=self.leader_alive)
        self.wall0 = now + (self.settings.start_delay if self.settings.mode == "realtime" else 0.0)
        params: dict[str, Any] = {**self.settings.to_params(), "wall0": self.wall0}
        self._start_msg = encode(Control(command="start", params=params))
        self.bus.publish(self.keys.control(), self._start_msg)
        self.phase, self.phase_since = RUNNING, now
        self._event(0.0, "run_started", alive=sorted(self.alive))
        if self.settings.mode == "lockstep":
            self._publish_step(now)

    def _publish_step(self, now: float) -> None:
        """Send every robot its pose at the current step, then the clock."""
        k, t = self.step, self.step * self.sc.dt
        for i in range(self.n):
            x, y, th = self._odometry(i, t, lockstep=True)
            self.bus.publish(
                self.keys.odom(i),
                encode(Pose(robot=i, step=k, t=t, x=x, y=y, theta=th, t_wall=now)),
            )
        self.bus.publish(self.keys.clock(), encode(Clock(step=k, t=t, running=True)))
        self.step_since = now

    def _lockstep_advance(self, now: float) -> None:
        k = self.step
        live = self.expected & self.alive
        pending = [i for i in live if self.arrived_cmd[i] < k]
        leader_pending = self.leader_alive and self.leader_step < k
        if pending or leader_pending:
            if now - self.step_since < self.settings.step_timeout:
                return
            self.step_timeouts += 1
            self._event(k * self.sc.dt, "step_timeout", robots=sorted(pending))
        for m in self.net.due(now, k):
            self._latch(m, now)
        # the watchdog, in steps: a robot whose newest command is too old stops
        stale = k - self.cmd_step >= self.watchdog_steps
        newly = stale & ~self._stopped_by_watchdog & (self.cmd_step >= 0)
        for i in np.flatnonzero(newly):
            self.watchdog_stops += 1
            self._event(k * self.sc.dt, "watchdog_stop", robot=int(i))
        self._stopped_by_watchdog = stale
        self.cmd[stale] = 0.0
        self._advance(now)
        if self.phase == RUNNING:
            self._publish_step(now)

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
        while self.step < target and self.phase == RUNNING:
            self._watchdog(now)
            self._advance(now)
        if self.phase != RUNNING:
            return
        self._watchdog(now)
        t = self.step * self.sc.dt
        for i in range(self.n):
            if pose_feed_cut(self.faults, t, i):
                continue  # the feed to this robot is cut: it hears nothing
            x, y, th = self.pose[i]
            self.bus.publish(
                self.keys.odom(i),
                encode(Pose(robot=i, step=self.step, t=t, x=x, y=y, theta=th, t_wall=now)),
            )
        self.bus.publish(self.keys.clock(), encode(Clock(step=self.step, t=t, running=True)))
        self._advance(now)

    def _odometry(self, i: int, t: float, lockstep: bool) -> tuple[float, float, float]:
        """Robot i's measured pose; while its feed is cut in lockstep, the pose of
        the cut's start (the estimate freezes: lockstep cannot skip a message)."""
        if lockstep and pose_feed_cut(self.faults, t, i):
            frozen = self._frozen_odom.setdefault(i, self.pose[i].copy())
            return float(frozen[0]), float(frozen[1]), float(frozen[2])
        self._frozen_odom.pop(i, None)
        return float(self.pose[i, 0]), float(self.pose[i, 1]), float(self.pose[i, 2])

    def _fault_events(self) -> None:
        """Record the scripted faults that begin or end at the current step."""
        # compare step numbers, not float times: t + dt can round onto the next step
        k, dt = self.step, self.sc.dt
        for f in self.faults:
            if max(0, math.ceil(f.at / dt - 1e-9)) == k:
                self._event(f.at, "fault", what=f.describe())
            if f.duration and math.ceil((f.at + f.duration) / dt - 1e-9) == k:
                self._event(f.at + f.duration, "fault_end", what=f.describe())

    def _watchdog(self, now: float) -> None:
        """The base's watchdog: no fresh command within `watchdog` wall s → stop."""
        stale = now - self.cmd_wall > self.settings.watchdog
        newly = stale & ~self._stopped_by_watchdog & (self.cmd_step >= 0)
        for i in np.flatnonzero(newly):
            self.watchdog_stops += 1
            self._event(self.step * self.sc.dt, "watchdog_stop", robot=int(i))
        self._stopped_by_watchdog = stale
        self.cmd[stale] = 0.0

    def _advance(self, now: float) -> None:
        """Record step k, detect collisions, integrate to k+1."""
        k, t = self.step, self.step * self.sc.dt
        self._collisions(t)
        if self.faults:
            self._fault_events()
        if self.viz is not None and k % self._viz_every == 0:
            self._log_viz(t)
        self.recorder.append(
            t, self.pose, self.desired, self.cmd[:, 0], self.cmd[:, 1], self.frozen, self.leader
        )
        self.pose = integrate_unicycle(self.pose, self.cmd[:, 0], self.cmd[:, 1], self.sc.dt)
        self.step = k + 1
        if now - self._last_status > 0.2:
            self._status(now)
        if self.step >= self.n_steps:
            self.bus.publish(
                self.keys.clock(),
                encode(Clock(step=self.step, t=self.step * self.sc.dt, running=False)),
            )
            self.bus.publish(self.keys.control(), encode(Control(command="stop")))
            self.phase, self.phase_since = DRAINING, now

    def _collisions(self, t: float) -> None:
        p = self.pose[:, :2]
        bodies = np.concatenate([p, self.sc.obstacles])
        d = np.hypot(*(p[:, None, :] - bodies[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(d[:, : self.n], np.inf)
        inside = d < self._collision_radius
        new = inside & ~self._in_collision
        if new.any():
            for i, j in zip(*np.nonzero(new), strict=True):
                if j < self.n and j < i:
                    continue  # a robot pair is one collision, seen from the lower id
                self.collisions += 1
                other = f"robot {j}" if j < self.n else f"obstacle {j - self.n}"
                self._event(t, "collision", robot=int(i), other=other, distance=float(d[i, j]))
        self._in_collision = inside
        if self.n > 1 or self.sc.n_obstacles:
            self.min_distance = min(self.min_distance, float(d.min()))

    def _log_viz(self, t: float) -> None:
        sc = self.sc
        self.viz.log_robots(
            t,
            self.pose,
            np.arange(self.n),
            sc.radius,
            sc.range,
            desired=self.desired,
            frozen=self.frozen,
        )
        if np.isfinite(self.leader).all():
            self.viz.log_leader(t, self.leader)
        for i in range(self.n):
            vals = self.tel_values[i]
            series = {k: float(vals[k]) for k in ("E_x", "E_y", "e_theta") if k in vals}
            series.update(
                v=float(self.cmd[i, 0]), w=float(self.cmd[i, 1]), frozen=float(self.frozen[i])
            )
            if "pose_age_ms" in vals:
                series["pose_age_ms"] = float(vals["pose_age_ms"])
            self.viz.log_scalars(t, i, series)

    def _event(self, t: float, kind: str, **data: Any) -> None:
        """Record an event, and show it in the live view."""
        self.recorder.event(t, kind, **data)
        if self.viz is not None:
            detail = ", ".join(f"{k}={v}" for k, v in data.items())
            self.viz.log_event(
                t,
                f"{kind} {detail}".strip(),
                level="WARN"
                if kind
                in ("collision", "watchdog_stop", "agent_lost", "leader_lost", "step_timeout")
                else "INFO",
            )

    def _status(self, now: float) -> None:
        self._last_status = now
        live = self.leader[:2] + self.sc.displacements
        err = np.hypot(*(live - self.pose[:, :2]).T)
        params = {
            "step": self.step,
            "steps": self.n_steps,
            "t": self.step * self.sc.dt,
            "collisions": self.collisions,
            "min_distance": self.min_distance if math.isfinite(self.min_distance) else -1.0,
            "max_error": float(np.nanmax(err)) if np.isfinite(err).any() else -1.0,
            "alive": len(self.alive),
        }
        self.bus.publish(self.keys.status(), encode(Control(command="status", params=params)))

    # --- results ------------------------------------------------------------------

    def latency(self) -> dict[str, Any]:
        agents: dict[str, Any] = {}
        for i in range(self.n):
            s = self.summaries.get(i, {})
            agents[str(i)] = {
                "sense_act_ms": self.sense_act_robot[i].summary(),
                "pose_age_ms": {q: s.get(f"pose_age_ms_{q}") for q in ("p50", "p99", "max")},
                "pose_age_sim_ms": {
                    q: s.get(f"pose_age_sim_ms_{q}") for q in ("p50", "p99", "max")
                },
                "missed_deadlines": s.get("missed_deadlines"),
                "ticks": s.get("ticks"),
                "computes": s.get("computes"),
                "dropped_messages": s.get("dropped"),
                "summary_received": bool(s),
            }
        age_p99 = [a["pose_age_ms"]["p99"] for a in agents.values() if a["pose_age_ms"]["p99"]]
        return {
            "mode": self.settings.mode,
            "speed": self.settings.speed,
            "settings": self.settings.to_params(),
            "sense_act_ms": self.sense_act.summary(),
            "pose_age_ms_p99_max_over_agents": max(age_p99) if age_p99 else None,
            "missed_deadlines_total": sum(a["missed_deadlines"] or 0 for a in agents.values()),
            "worldsim_dropped": self.drops.snapshot(),
            "step_timeouts": self.step_timeouts,
            "watchdog_stops": self.watchdog_stops,
            "agents": agents,
        }

    def _finish(self, now: float) -> None:
        self._event(self.step * self.sc.dt, "run_finished", collisions=self.collisions)
        self.recorder.close()
        if self.viz is not None:
            self.viz.close()
        lat = self.latency()
        write_json(self.out / "latency.json", lat)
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
        }
        self.metrics = write_results(self.out, tr, self.sc, extra_metrics=extra, report=self.report)
        self.phase = DONE
