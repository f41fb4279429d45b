"""Seeds of twin runs that must not share noise.

The twin draws its noise in sample order from its seed, so two runs with one seed share one
white-noise stream and one pair of eccentricity phases: runs of every terrain and speed would carry
the same texture realisation, and per-speed figures (a torque-vs-speed line fit, per-speed cutoffs)
would move together. A plan of runs gives each its own seed, spawned from the plan's seed by what
the run is, so the seed does not depend on the order the runs are made in or which others exist.
"""

from __future__ import annotations

import zlib

import numpy as np


def run_seed(plan_seed: int, terrain: str, speed_mps: float, *key: int) -> int:
    """The twin seed of one run of a plan: ``SeedSequence(plan_seed, spawn_key=(*key, crc32(terrain),
    speed in mm/s))``, the plan's own further ``key`` first (a role, a repeat)."""
    spawn_key = (*key, zlib.crc32(terrain.encode()), int(round(abs(speed_mps) * 1000.0)))
    return int(np.random.SeedSequence(plan_seed, spawn_key=spawn_key).generate_state(1, np.uint64)[0])
