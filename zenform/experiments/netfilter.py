"""The receiving side of the network impairment (model in zenform.experiments.impair)."""

from __future__ import annotations

from typing import Any

from zenform.config.scenario import Scenario
from zenform.experiments.impair import DelayQueue, Impairment


class NetFilter:
    """The scenario's network impairment, applied by one receiver to what it decodes.

    `admit` hands back the items usable right away and parks the others;
    `due` releases the parked ones whose time has come. In realtime the
    delays are wall seconds from arrival; in lockstep a message of step s with
    a delay of d steps becomes usable at step s + d, which keeps lockstep runs
    deterministic (see zenform.experiments.impair for the model and its seeding).
    """

    def __init__(self, sc: Scenario, receiver: int | str, mode: str) -> None:
        self.imp = Impairment(sc.network, sc.seed, receiver)
        self.perfect = self.imp.is_perfect
        self.mode = mode
        self.dt = sc.dt
        self.queue: Any = DelayQueue()
        self.lost = 0
        self.copies = 0
        # realtime, inputs taken in at ticks (stamped with the tick, up to a period
        # after they arrived): a copy due within `slack` of a tick goes at that tick,
        # so its age when used is its delay plus up to a period, as when stamped on
        # arrival (zenform.nodes.agent sets half its control period)
        self.slack = 0.0

    def admit(
        self, kind: str, sender: int | None, item: Any, step: int, arrival: float
    ) -> list[Any]:
        if self.perfect:
            return [item]
        if self.mode == "lockstep":
            # the step's own numbers: a pose that was never routed here (spatial
            # interest) does not shift what happens to the next (impair.deliveries)
            delays: list[Any] = self.imp.deliveries_steps(kind, sender, self.dt, step)
            at: float = step
        else:
            delays = self.imp.deliveries(kind, sender)
            at = arrival
        if not delays:
            self.lost += 1
            return []
        self.copies += len(delays)
        self.queue.push(item, at, delays)
        return self.queue.pop_due(at)  # a zero delay is usable at once

    def due(self, now: float, step: int) -> list[Any]:
        if self.perfect or not len(self.queue):
            return []
        return self.queue.pop_due(step if self.mode == "lockstep" else now + self.slack)
