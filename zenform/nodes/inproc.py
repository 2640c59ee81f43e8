"""Run worldsim, leader and agents in one thread over the in-memory bus.

The nodes are the very ones the processes run; only the bus (InMemoryBus)
and the clock (a fake wall clock advanced by the driver) differ. Lockstep
runs here equal the reference simulator; realtime runs are deterministic
because the fake clock ticks every node at its period exactly.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from zenform.config.scenario import Scenario
from zenform.config.settings import RunSettings
from zenform.nodes.agent import AgentNode
from zenform.nodes.leader import LeaderNode
from zenform.nodes.world import WorldNode
from zenform.transport.memory import InMemoryBus
from zenform.transport.wire import Keys

Hook = Callable[[float, WorldNode, list[AgentNode], LeaderNode], None]


def run_inproc(
    sc: Scenario,
    settings: RunSettings,
    out: str | Path,
    *,
    namespace: str = "zenform/inproc",
    report: bool = False,
    max_wall: float = 1e6,
    hook: Hook | None = None,
) -> WorldNode:
    """Run to the end; returns the finished WorldNode (metrics in .metrics).

    max_wall bounds the fake wall time so a stuck run ends; hook(now, world,
    agents, leader) is called every round (tests inject faults with it).
    """
    hub = InMemoryBus.create_hub()
    keys = Keys(namespace)
    clock = [1000.0]  # the fake wall clock, also stamping inbox arrivals
    world = WorldNode(hub.client(), keys, sc, settings, out, report=report)
    leader = LeaderNode(hub.client(), keys, sc, settings)
    agents = [AgentNode(hub.client(), keys, sc, i, settings) for i in range(sc.n_robots)]
    nodes: list[WorldNode | LeaderNode | AgentNode] = [world, leader, *agents]
    for node in nodes:
        node.inbox.clock = lambda: clock[0]
    world.start(clock[0])
    leader.start()
    for a in agents:
        if not a.start():
            raise RuntimeError(f"agent {a.i}: worldsim did not answer the obstacle query")
    start = clock[0]

    def poll_all() -> None:
        for node in nodes:
            node.poll(clock[0])
        if hook:
            hook(clock[0], world, agents, leader)

    if settings.mode == "lockstep":
        while not world.done and clock[0] - start < max_wall:
            poll_all()
            clock[0] += 1e-4
    else:
        while world.phase == "waiting" and clock[0] - start < max_wall:
            poll_all()
            clock[0] += 1e-3
        poll_all()  # everyone hears "start"
        # discrete events: each node ticks exactly on its phase-shifted schedule
        periods = {id(world): sc.dt / settings.speed, id(leader): leader.period()}
        periods.update({id(a): a.control_period() for a in agents})
        due = {id(world): world.wall0, id(leader): leader.anchor()}
        due.update({id(a): a.anchor() for a in agents})
        while not world.done and clock[0] - start < max_wall:
            clock[0] = max(clock[0], min(due.values()))
            for node in nodes:
                if due[id(node)] <= clock[0]:
                    node.poll(clock[0])
                    node.tick(clock[0])
                    due[id(node)] += periods[id(node)]
            # odometry-triggered agents act when their neighbours' poses of the step
            # are in: in memory those were all published in this same instant
            for a in agents:
                if a.on_odom:
                    a.poll(clock[0])
            if world.phase == "draining":
                poll_all()
                clock[0] += 1e-3
            elif hook:
                hook(clock[0], world, agents, leader)
    for node in nodes:
        node.close()
    return world
