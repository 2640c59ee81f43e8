"""The `[agent]` section: how agents account for the age of what they hear, parsed once.

[agent]
predict = "dead_reckoning"   # "none" (default, the paper's law) | "dead_reckoning" | "law"
publish_delta = 0.02         # m; 0 (default) = publish the pose every tick
heartbeat = 1.0              # s; send-on-delta publishes at least this often
publish_near = true          # send-on-delta sends every tick while a neighbour may be in APF range
predict_own = true           # (default) realtime: the own pose carried to when the command acts

What each does, and how the reference simulator models it, is
docs/reckoning.md; the functions are zenform.law.reckoning.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from zenform.config.errors import check_keys, fail

PREDICTS = ("none", "dead_reckoning", "law")
_KEYS = {"predict", "publish_delta", "heartbeat", "publish_near", "predict_own"}


@dataclass(frozen=True)
class SensingConfig:
    """The parsed [agent] section. The defaults are the paper's law: exactly in
    lockstep; in realtime the own pose is taken where the base is when the
    command acts (predict_own), as the paper's robot acts on its present pose."""

    predict: str = "none"
    publish_delta: float = 0.0  # m
    heartbeat: float = 1.0  # s; also how far ahead a dead-reckoned estimate may run
    # with send-on-delta: every tick while a neighbour may be within APF range
    # (zenform.law.reckoning.near), on delta only beyond it
    publish_near: bool = False
    # realtime: the law acts on the own pose carried from its stamp to when the
    # command it computes takes over, along the commands the base held meanwhile
    # (zenform.law.reckoning.own_pose); lockstep has no such lag
    predict_own: bool = True

    @property
    def dead_reckoning(self) -> bool:
        return self.predict == "dead_reckoning"

    @property
    def law(self) -> bool:
        """predict = "law": every robot's law run forward from the poses heard."""
        return self.predict == "law"

    @property
    def on_delta(self) -> bool:
        """True if poses are sent on delta (not every tick)."""
        return self.publish_delta > 0.0

    @property
    def is_paper(self) -> bool:
        return self.predict == "none" and not self.on_delta


def _number(v: Any, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise fail(key, v, "a finite number")
    return float(v)


def parse_sensing(raw: Any) -> SensingConfig:
    """Validate a raw [agent] table; every error names the full key."""
    if raw is None:
        return SensingConfig()
    if not isinstance(raw, Mapping):
        raise fail("agent", raw, "a table")
    check_keys(raw, "agent", _KEYS)
    predict = raw.get("predict", "none")
    if predict not in PREDICTS:
        raise fail("agent.predict", predict, 'one of "none", "dead_reckoning", "law"')
    delta = _number(raw.get("publish_delta", 0.0), "agent.publish_delta")
    if delta < 0:
        raise fail("agent.publish_delta", delta, "a distance >= 0 (m; 0: every tick)")
    heartbeat = _number(raw.get("heartbeat", 1.0), "agent.heartbeat")
    if heartbeat <= 0:
        raise fail("agent.heartbeat", heartbeat, "a period > 0 (s)")
    near = raw.get("publish_near", False)
    if not isinstance(near, bool):
        raise fail("agent.publish_near", near, "true or false")
    own = raw.get("predict_own", True)
    if not isinstance(own, bool):
        raise fail("agent.predict_own", own, "true or false")
    if predict == "law" and delta > 0:
        # the law's prediction starts from one pose of every robot at one step:
        # poses sent on delta are of different ages, with gaps (docs/reckoning.md)
        raise fail("agent.publish_delta", delta, '0 with agent.predict = "law" (every tick)')
    return SensingConfig(predict, delta, heartbeat, near, own)
