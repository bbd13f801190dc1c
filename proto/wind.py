"""The wind-shift rule, as the protocol states it (proto/README.md, "Cell codec").

Layer k of the grid moves along +x at ``speeds[min(k, len(speeds) - 1)]``
cells per tick (the last speed holds for the layers above).  A speed is read
as the nearest fraction p/q with q <= 10**6 (``Fraction.limit_denominator``:
0.3333333333333333 is exactly 1/3).  After t ticks a layer at speed v has
moved floor(v·t) cells, so the step from tick t to t + 1 shifts it by
``floor(v·(t + 1)) - floor(v·t)`` cells.  Exact rational arithmetic makes the
shift a function of the tick alone: a viewer that joins late computes the
same shifts as the server, with no accumulator to carry.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Sequence

import numpy as np

#: Wind speeds are read as the nearest fraction with at most this denominator.
WIND_DENOMINATOR = 10**6


def speed_fraction(speed: float) -> Fraction:
    """The exact speed the protocol uses for ``speed``: the nearest fraction with denominator <= 10**6."""
    if not math.isfinite(speed):
        raise ValueError(f"wind speed must be finite, got {speed!r}")
    return Fraction(speed).limit_denominator(WIND_DENOMINATOR)


def layer_fractions(speeds: Sequence[float], nz: int) -> tuple[Fraction, ...]:
    """The exact speed of each of ``nz`` layers (the last speed holds for the layers above)."""
    if not speeds:
        raise ValueError("wind needs at least one speed")
    if nz < 1:
        raise ValueError(f"a grid has at least one layer, got nz = {nz}")
    exact = [speed_fraction(float(v)) for v in speeds]
    return tuple(exact[min(k, len(exact) - 1)] for k in range(nz))


def step_shift(v: Fraction, tick: int) -> int:
    """Cells a layer at exact speed ``v`` moves during the step from ``tick`` to ``tick + 1``."""
    return math.floor(v * (tick + 1)) - math.floor(v * tick)


def shifts_for(fractions: Sequence[Fraction], tick: int) -> np.ndarray:
    """:func:`wind_shifts` from already-exact layer speeds (one per layer)."""
    moved = {v: step_shift(v, tick) for v in set(fractions)}
    return np.array([moved[v] for v in fractions], dtype=np.int32)


def wind_shifts(speeds: Sequence[float], nz: int, tick: int) -> np.ndarray:
    """Integer shift along +x of each of ``nz`` layers during the step from ``tick`` to ``tick + 1`` (int32, shape (nz,))."""
    return shifts_for(layer_fractions(speeds, nz), tick)
