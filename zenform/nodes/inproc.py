"""Run worldsim, leader and agents in one thread over the in-memory bus.

The nodes are the very ones the processes run; only the bus (InMemoryBus)
and the clock (a fake wall clock advanced by the driver) differ. Lockstep
runs here equal the reference simulator; realtime runs are deterministic
because the fake clock ticks every node at its period exactly.

The process faults of [[faults]] are carried out here as the launcher
(launch/main.py) does with processes, at the first step at or after their
time: a killed node is closed (no more messages, its liveliness token gone);
a stopped one is neither polled nor ticked until its duration is over (its
inbox fills, as a SIGSTOPped process's socket does); a restarted one is
closed and replaced by a fresh node that rejoins through worldsim's run
state. Each is reported to worldsim once carried out (fault_report), which
records it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from pathlib import Path

from zenform.config.scenario import Scenario
from zenform.config.settings import RunSettings
from zenform.experiments.faults import fault_report, process_edges
from zenform.nodes.agent import AgentNode
from zenform.nodes.leader import LeaderNode
from zenform.nodes.world import WorldNode
from zenform.transport.memory import InMemoryBus, InMemoryHub
from zenform.transport.wire import Keys, encode

Hook = Callable[[float, WorldNode, list[AgentNode], LeaderNode], None]
Node = WorldNode | LeaderNode | AgentNode


class _Cast:
    """The nodes of the run and what the process faults did to them."""

    def __init__(
        self,
        hub: InMemoryHub,
        keys: Keys,
        sc: Scenario,
        settings: RunSettings,
        clock: list[float],
        world: WorldNode,
        robots: list[int],
    ) -> None:
        self.hub, self.keys, self.sc, self.settings, self.clock = hub, keys, sc, settings, clock
        self.world = world
        self.leader: LeaderNode | None = self._leader()
        self.agents: dict[int, AgentNode] = {i: self._agent(i) for i in robots}
        self.ids = frozenset(robots)  # the robots run here: a fault on another is not ours
        self.paused: set[int] = set()  # robots whose agent is stopped
        self.last: LeaderNode = self.leader  # for the hook: the newest leader, even dead
        self.reporter = hub.client()  # the executor's own session, as the launcher's
        self.step_done = -1  # the faults of every step up to this one were carried out
        self.due: dict[int, float] = {}  # realtime: id(node) → next tick
        self.started: list[Node] = []  # nodes born during the run, to schedule

    def _leader(self) -> LeaderNode:
        node = LeaderNode(self.hub.client(), self.keys, self.sc, self.settings)
        node.inbox.clock = lambda: self.clock[0]
        return node

    def _agent(self, i: int) -> AgentNode:
        node = AgentNode(self.hub.client(), self.keys, self.sc, i, self.settings)
        node.inbox.clock = lambda: self.clock[0]
        return node

    def running(self) -> list[Node]:
        """The nodes to poll and tick now, in a fixed order."""
        out: list[Node] = [self.world]
        if self.leader is not None:
            out.append(self.leader)
        out += [a for i, a in sorted(self.agents.items()) if i not in self.paused]
        return out

    def every(self) -> list[Node]:
        out: list[Node] = [self.world]
        if self.leader is not None:
            out.append(self.leader)
        return out + [a for _, a in sorted(self.agents.items())]

    def agent_list(self) -> list[AgentNode]:
        return [a for _, a in sorted(self.agents.items())]

    def carry_out(self) -> None:
        """The process faults of every step worldsim reached since the last call."""
        if self.world.phase not in ("running", "draining"):
            return
        while self.step_done < self.world.step:
            self.step_done += 1
            edges = process_edges(self.sc.faults, self.step_done, self.sc.dt, self.sc.n_steps)
            for n, f, edge in edges:
                # reported either way: a lockstep worldsim holds the step until then
                done = self._do(f.kind, f.robot, edge)
                msg = encode(fault_report(n, edge, skipped=not done))
                self.reporter.publish(self.keys.control(), msg)

    def _do(self, kind: str, robot: int | None, edge: str) -> bool:
        """Carry out one fault edge; False if there was nothing to do it to."""
        now = self.clock[0]
        if kind == "kill_leader" or kind == "restart_leader":
            old, self.leader = self.leader, None
            if old is not None:
                old.close()
            if kind == "restart_leader":
                self.leader = self.last = self._leader()
                self.leader.start()
                self._born(self.leader, now)
            return old is not None or kind == "restart_leader"
        assert robot is not None
        if robot not in self.ids:  # left out of the run (--robots): as the launcher does
            return False
        agent = self.agents.get(robot)
        if kind == "stop_agent":
            if edge == "begin":
                if agent is None or robot in self.paused:
                    return False
                self.paused.add(robot)
                return True
            if robot not in self.paused:
                return False
            self.paused.discard(robot)
            if agent is not None:
                self._born(agent, now)  # its ticks resume on its schedule, none replayed
            return True
        if agent is not None:
            agent.close()
            del self.agents[robot]
            self.paused.discard(robot)
        if kind == "kill_agent":
            return agent is not None
        fresh = self._agent(robot)
        if not fresh.start():
            raise RuntimeError(f"restarted agent {robot}: worldsim did not answer")
        self.agents[robot] = fresh
        self._born(fresh, now)
        return True

    def _born(self, node: Node, now: float) -> None:
        """A node (re)entering the run: it reads its inbox, and in realtime gets
        its next tick on its own phase-shifted schedule."""
        node.poll(now)  # a joiner takes the run state's start message here
        if self.settings.mode != "realtime":
            return
        period = _period(node, self.sc, self.settings)
        a = node.anchor() if not isinstance(node, WorldNode) else self.world.wall0
        self.due[id(node)] = a + max(0, math.ceil((now - a) / period - 1e-9)) * period


def _period(node: Node, sc: Scenario, settings: RunSettings) -> float:
    if isinstance(node, AgentNode):
        return node.control_period()
    if isinstance(node, LeaderNode):
        return node.period()
    return sc.dt / settings.speed


def run_inproc(
    sc: Scenario,
    settings: RunSettings,
    out: str | Path,
    *,
    namespace: str = "zenform/inproc",
    report: bool = False,
    max_wall: float = 1e6,
    hook: Hook | None = None,
    robots: Iterable[int] | None = None,
) -> WorldNode:
    """Run to the end; returns the finished WorldNode (metrics in .metrics).

    max_wall bounds the fake wall time so a stuck run ends; hook(now, world,
    agents, leader) is called every round (tests inject faults with it);
    `robots` are the agents started (default all: worldsim expects all).
    """
    hub = InMemoryBus.create_hub()
    keys = Keys(namespace)
    clock = [1000.0]  # the fake wall clock, also stamping inbox arrivals
    world = WorldNode(hub.client(), keys, sc, settings, out, report=report)
    world.inbox.clock = lambda: clock[0]
    ids = sorted(set(range(sc.n_robots) if robots is None else robots))
    cast = _Cast(hub, keys, sc, settings, clock, world, ids)
    world.start(clock[0])
    assert cast.leader is not None
    cast.leader.start()
    for a in cast.agent_list():
        if not a.start():
            raise RuntimeError(f"agent {a.i}: worldsim did not answer the obstacle query")
    start = clock[0]

    def call_hook() -> None:
        if hook:
            hook(clock[0], world, cast.agent_list(), cast.last)

    def poll_all() -> None:
        for node in cast.running():
            node.poll(clock[0])
        cast.carry_out()
        call_hook()

    try:
        try:
            _run_all(world, cast, sc, settings, clock, start, max_wall, poll_all, call_hook)
        except KeyboardInterrupt:  # Ctrl-C: the run ends as a run of processes does
            world.stop(clock[0], "interrupted")  # stop to everyone, then the results
            end = clock[0] + 60.0  # fake seconds: worldsim's wait for the summaries is 2
            while not world.done and clock[0] < end:
                poll_all()
                clock[0] += 1e-3
            raise Interrupted(world) from None  # its caller stops too, the results written
    finally:
        for node in cast.every():
            node.close()
        cast.reporter.close()
    return world


class Interrupted(KeyboardInterrupt):
    """An in-memory run stopped by Ctrl-C (or SIGTERM where its caller makes that
    one): `world` wrote the results of the run so far."""

    def __init__(self, world: WorldNode) -> None:
        super().__init__("interrupted")
        self.world = world


def _run_all(
    world: WorldNode,
    cast: _Cast,
    sc: Scenario,
    settings: RunSettings,
    clock: list[float],
    start: float,
    max_wall: float,
    poll_all: Callable[[], None],
    call_hook: Callable[[], None],
) -> None:
    """run_inproc's rounds until worldsim is done (or max_wall fake seconds)."""
    if settings.mode == "lockstep":
        hub, idle = cast.hub, 0
        while not world.done and clock[0] - start < max_wall:
            sent = hub.published
            poll_all()
            # a round in which nobody said anything waits for a timeout: skip
            # ahead, faster the longer it lasts (a step timeout of 2 s was 20,000
            # rounds); a round that moved keeps the small step
            idle = min(idle + 1, 7) if hub.published == sent else 0  # 1e-4 · 2^7 > 1e-2
            if world.phase == "waiting":
                clock[0] += 1e-2  # nothing moves while worldsim waits for the missing
            else:
                clock[0] += min(1e-4 * 2**idle, 1e-2)
    else:
        while world.phase == "waiting" and clock[0] - start < max_wall:
            poll_all()
            clock[0] += 1e-3
        poll_all()  # everyone hears "start"
        # discrete events: each node ticks exactly on its phase-shifted schedule
        due = cast.due
        due[id(world)] = world.wall0
        if cast.leader is not None:
            due[id(cast.leader)] = cast.leader.anchor()
        due.update({id(a): a.anchor() for a in cast.agent_list()})
        while not world.done and clock[0] - start < max_wall:
            nodes = cast.running()
            clock[0] = max(clock[0], min(due[id(n)] for n in nodes))
            for node in nodes:
                if due[id(node)] <= clock[0]:
                    node.poll(clock[0])
                    node.tick(clock[0])
                    due[id(node)] += _period(node, sc, settings)
            # odometry-triggered agents act when their neighbours' poses of the step
            # are in: in memory those were all published in this same instant
            for node in nodes:
                if isinstance(node, AgentNode) and node.on_odom:
                    node.poll(clock[0])
            cast.carry_out()
            if world.phase == "draining":
                for node in cast.running():
                    node.poll(clock[0])
                clock[0] += 1e-3
            call_hook()
