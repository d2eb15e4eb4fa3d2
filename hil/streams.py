"""Named random streams spawned from the scenario seed.

Every random quantity in the simulator (sensor noise, turn-on constants, link loss, fault
probabilities) draws from its own stream, named by a ``/``-separated path such as ``"imu/white"``
or ``"fault/3"``. The sensors, the faults and the links all take their streams from here, so this
module sits below them and imports nothing of the simulator.
"""

from __future__ import annotations

import zlib

import numpy as np


def rng_stream(seed: int, name: str) -> np.random.Generator:
    """The named child stream of the scenario seed.

    ``name`` is a ``/``-separated path (``"imu"``, ``"imu/white"``, ``"fault/3"``); each component
    becomes one spawn-key word (CRC-32 of its text), as ``SeedSequence.spawn`` builds keys.
    """
    key = tuple(zlib.crc32(part.encode()) for part in name.split("/"))
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=key))
