"""Seeded random streams: one independent stream per (seed, purpose, indices).

Every node of the graph draws its randomness from the same named streams as the core runner,
so a given seed gives the same numbers whatever process or message order computes them.
"""
import zlib

import numpy as np


def stream(seed: int, purpose: str, *indices: int) -> np.random.Generator:
    key = [int(seed), zlib.crc32(purpose.encode())] + [int(i) for i in indices]
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(key)))
