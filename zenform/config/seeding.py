"""Seeding: one numpy Generator per purpose, spawned from the scenario seed.

Following Gymnasium: no global RNG. Each consumer (the start-pose generator,
the impairment of robot 3's incoming poses, ...) derives its own stream from
`SeedSequence(seed, spawn_key=...)` keyed by a stable name, so adding a new
consumer never shifts the numbers another one draws.
"""

from __future__ import annotations

import zlib

import numpy as np


def _key_part(k: str | int) -> int:
    return k if isinstance(k, int) else zlib.crc32(k.encode("utf-8"))


def rng_for(seed: int, *key: str | int) -> np.random.Generator:
    """A Generator for `seed` and a stable key such as ("net", "pose", 3)."""
    ss = np.random.SeedSequence(seed, spawn_key=tuple(_key_part(k) for k in key))
    return np.random.default_rng(ss)
