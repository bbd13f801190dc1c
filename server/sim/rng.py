"""Counter-based randomness: every draw is a hash of (seed, tick, purpose, cell).

No generator state exists, so a run is reproducible bit for bit on any device,
from any starting tick, and the NumPy reference draws exactly what the kernels
draw.  The per-cell part (:func:`cell_random`) is mirrored in
``kernels/cl/flatcloud.h``; the per-tick keys are computed here on the host and
passed to the kernels as two 32-bit arguments.
"""

from __future__ import annotations

import enum

import numpy as np

_M32 = 0xFFFFFFFF


class Purpose(enum.IntEnum):
    """Independent streams of draws, one per random decision of a tick."""

    EXTINCTION = 1
    SUPPLY_HUM = 2
    SUPPLY_ACT = 3


def lowbias32(x: int) -> int:
    """Chris Wellons' 32-bit integer hash (bias ≈ 0.17); a bijection on uint32."""
    x &= _M32
    x ^= x >> 16
    x = (x * 0x7FEB352D) & _M32
    x ^= x >> 15
    x = (x * 0x846CA68B) & _M32
    x ^= x >> 16
    return x


def tick_keys(seed: int, tick: int, purpose: Purpose) -> tuple[int, int]:
    """The two 32-bit keys of one (seed, tick, purpose) stream."""
    k1 = lowbias32(lowbias32((seed & _M32) ^ lowbias32(int(purpose))) ^ (seed >> 32))
    k2 = lowbias32(lowbias32((tick & _M32) ^ k1) ^ (tick >> 32))
    return k1, k2


def lowbias32_array(x: np.ndarray) -> np.ndarray:
    x = x.astype(np.uint32, copy=True)
    x ^= x >> np.uint32(16)
    x *= np.uint32(0x7FEB352D)
    x ^= x >> np.uint32(15)
    x *= np.uint32(0x846CA68B)
    x ^= x >> np.uint32(16)
    return x


def cell_random(keys: tuple[int, int], cells: np.ndarray) -> np.ndarray:
    """32-bit draw of each cell index: lowbias32(lowbias32(cell ^ k1) ^ k2)."""
    k1, k2 = (np.uint32(k) for k in keys)
    return lowbias32_array(lowbias32_array(cells.astype(np.uint32) ^ k1) ^ k2)
