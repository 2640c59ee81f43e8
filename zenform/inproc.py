"""Run worldsim, leader and agents in one thread over the in-memory bus.

The nodes are the very ones the processes run; only the bus (InMemoryBus)
and the clock (a fake wall clock advanced by the driver) differ. Lockstep
runs here equal the reference simulator; realtime runs are deterministic
because the fake clock ticks every node at its period exactly.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from zenform.agent_node import AgentNode
from zenform.bus import InMemoryBus
from zenform.leader_node import LeaderNode
from zenform.node import RunSettings
from zenform.scenario import Scenario
from zenform.wire import Keys
from zenform.world_node import WorldNode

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
    now = 1000.0
    world = WorldNode(hub.client(), keys, sc, settings, out, report=report)
    world.start(now)
    leader = LeaderNode(hub.client(), keys, sc, settings)
    leader.start()
    agents = [AgentNode(hub.client(), keys, sc, i, settings) for i in range(sc.n_robots)]
    for a in agents:
        if not a.start():
            raise RuntimeError(f"agent {a.i}: worldsim did not answer the obstacle query")
    nodes: list[WorldNode | LeaderNode | AgentNode] = [world, leader, *agents]
    start = now
    if settings.mode == "lockstep":
        while not world.done and now - start < max_wall:
            for node in nodes:
                node.poll(now)
            if hook:
                hook(now, world, agents, leader)
            now += 1e-4
    else:
        # discrete events: every node ticks exactly at its period on the fake clock
        periods = {id(world): sc.dt / settings.speed, id(leader): leader.period()}
        periods.update({id(a): a.control_period() for a in agents})
        due = dict.fromkeys(periods, now)
        while not world.done and now - start < max_wall:
            now = min(due.values())
            for node in nodes:
                node.poll(now)
            for node in nodes:
                if due[id(node)] <= now:
                    node.tick(now)
                    due[id(node)] += periods[id(node)]
            for node in nodes:
                node.poll(now)
            if hook:
                hook(now, world, agents, leader)
    for node in nodes:
        node.close()
    return world
