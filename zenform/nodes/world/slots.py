"""Slot claiming: which robot an agent started without an id drives.

Claims are answered on the bus's thread while liveliness changes arrive on
the node's, hence the lock around the live set and the reservations.
"""

from __future__ import annotations

import threading


class Slots:
    """The expected robots, which have a live agent, and the reservations.

    A claim gets the lowest expected robot with neither a live agent nor a
    reservation younger than `hold` s; a repeated claim (a retried query, the
    same token) gets the same slot.
    """

    def __init__(self, expected: set[int], hold: float = 15.0) -> None:
        self.expected = set(expected)
        self.hold = hold  # s a claimed slot waits for its agent to come alive
        self.alive: set[int] = set()
        # robot -> (claim token, wall time the reservation lapses)
        self.reserved: dict[int, tuple[str, float]] = {}
        self._lock = threading.Lock()

    def claim(self, token: str, now: float) -> int | None:
        """The robot reserved for `token` at wall time `now`, None if all are taken."""
        with self._lock:
            for i, (tok, _) in self.reserved.items():
                if tok == token:
                    return i
            taken = self.alive | {i for i, (_, until) in self.reserved.items() if until > now}
            free = sorted(self.expected - taken)
            if not free:
                return None
            self.reserved[free[0]] = (token, now + self.hold)
            return free[0]

    def set_alive(self, robot: int, alive: bool) -> bool:
        """Robot's agent came alive (its reservation is fulfilled) or went away;
        returns whether it was alive before."""
        with self._lock:
            was_alive = robot in self.alive
            if alive:
                self.alive.add(robot)
                self.reserved.pop(robot, None)
            else:
                self.alive.discard(robot)
        return was_alive
