"""The wind-shift rule of the protocol (proto/wind.py) and the scene's use of it."""

from __future__ import annotations

import math
import random
from fractions import Fraction

import numpy as np
import pytest

from flatcloud.proto.wind import WIND_DENOMINATOR, layer_fractions, speed_fraction, wind_shifts
from flatcloud.server.sim.scene import Scene


def oracle(speeds, nz, tick):
    """The rule as the protocol document states it, written out independently."""
    out = []
    for k in range(nz):
        v = Fraction(speeds[min(k, len(speeds) - 1)]).limit_denominator(10**6)
        out.append(math.floor(v * (tick + 1)) - math.floor(v * tick))
    return out


@pytest.mark.parametrize("speed, expected", [
    (0.5, [0, 1, 0, 1, 0, 1, 0, 1]),
    (-0.25, [-1, 0, 0, 0, -1, 0, 0, 0]),
    (2.25, [2, 2, 2, 3, 2, 2, 2, 3]),
    (1 / 3, [0, 0, 1, 0, 0, 1, 0, 0]),
    (1.0, [1] * 8),
    (0.0, [0] * 8),
    (-1.5, [-2, -1, -2, -1, -2, -1, -2, -1]),
])
def test_fractional_speeds_by_hand(speed, expected):
    assert [int(wind_shifts([speed], 1, t)[0]) for t in range(8)] == expected


def test_speeds_are_read_as_the_nearest_exact_fraction():
    # 0.3333333333333333 (the float) is a little less than 1/3: without the rule, 3 ticks would move 0 cells.
    assert Fraction(1 / 3) * 3 < 1
    assert speed_fraction(1 / 3) == Fraction(1, 3)
    assert speed_fraction(0.1) == Fraction(1, 10)
    assert speed_fraction(0.7071067811865476).denominator <= WIND_DENOMINATOR
    # after t ticks a layer has moved exactly floor(v t) cells, however large t is
    t = 3_000_001
    assert sum(int(wind_shifts([1 / 3], 1, s)[0]) for s in range(t - 6, t)) == math.floor(Fraction(t, 3)) - math.floor(Fraction(t - 6, 3))
    assert int(wind_shifts([1 / 3], 1, 3 * 10**9 - 1)[0]) == 1


def test_last_speed_holds_for_the_layers_above():
    assert wind_shifts([0, 0.5, 1, 2], 6, 1).tolist() == [0, 1, 1, 2, 2, 2]
    assert layer_fractions([0.25], 3) == (Fraction(1, 4),) * 3
    assert wind_shifts([3], 4, 0).dtype == np.int32


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="at least one speed"):
        wind_shifts([], 4, 0)
    with pytest.raises(ValueError, match="finite"):
        wind_shifts([float("nan")], 4, 0)
    with pytest.raises(ValueError, match="at least one layer"):
        wind_shifts([1.0], 0, 0)


def test_matches_the_oracle_and_the_scene_for_many_speeds_and_ticks():
    rng = random.Random(9)
    fixed = [1 / 3, 0.5, -0.25, 2.25, 0.1, -1 / 7, 0.999999, 1e-7, 17.0]
    for trial in range(60):
        n = rng.randint(1, 5)
        speeds = [rng.choice(fixed) if rng.random() < 0.5 else round(rng.uniform(-3, 3), rng.randint(0, 6)) for _ in range(n)]
        nz = rng.randint(n, 8)
        scene = Scene(size=(8, 4, nz), wind=tuple(float(v) for v in speeds))
        for tick in [0, 1, 2, 3, rng.randint(0, 10**4), rng.randint(0, 10**9)]:
            expected = oracle(speeds, nz, tick)
            assert wind_shifts(speeds, nz, tick).tolist() == expected, (speeds, tick)
            assert scene.wind_shifts(tick).tolist() == expected, (speeds, tick)


def test_shifts_sum_to_the_distance_moved():
    for v in (1 / 3, 0.5, -0.25, 2.25, 0.37):
        total = sum(int(wind_shifts([v], 1, t)[0]) for t in range(1000))
        assert total == math.floor(speed_fraction(v) * 1000)
