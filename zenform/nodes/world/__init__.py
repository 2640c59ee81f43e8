"""worldsim's node, in parts each testable alone (see node.py for the wiring).

physics (the bases' held commands, integrated exactly), watchdog (one for
lockstep steps and realtime wall seconds), slots (slot claiming), collisions,
status (the live figures on world/status), latency (sense→act, latency.json),
events (fault edges, warning levels), view (the live viewer).
"""

from zenform.nodes.world.node import DONE, DRAINING, RUNNING, WAITING, WorldNode

__all__ = ["DONE", "DRAINING", "RUNNING", "WAITING", "WorldNode"]
