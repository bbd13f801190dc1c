"""proto/README.md's "The integer smoothing", implemented literally from its formulas, is SmoothingHistory bit for bit:
the weights, the zero outside the grid with the full divisor, the rounding, the spread blend and the restart rule."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.smoothing import Smoothing, SmoothingHistory, SmoothingKernel


def spec_weights(kernel: str, taps: int) -> list[int]:
    return [1] * taps if kernel == "box" else [math.comb(taps - 1, m) for m in range(taps)]


def spec_sums(plane_of, T: int, r: int, frames: int, kernel: str, shape) -> np.ndarray:
    """S_T(i, j, k) as the spec writes it: every tap of the window, cells outside the grid counting 0."""
    nz, ny, nx = shape
    ws, wt = spec_weights(kernel, 2 * r + 1), spec_weights(kernel, frames)
    out = np.zeros(shape, dtype=object)
    for k, j, i in itertools.product(range(nz), range(ny), range(nx)):
        total = 0
        for a in range(frames):
            plane = plane_of(T - a)
            for dz, dy, dx in itertools.product(range(-r, r + 1), repeat=3):
                z, y, x = k + dz, j + dy, i + dx
                if 0 <= z < nz and 0 <= y < ny and 0 <= x < nx and plane[z, y, x]:
                    total += wt[a] * ws[dx + r] * ws[dy + r] * ws[dz + r]
        out[k, j, i] = total
    return out


@pytest.mark.parametrize("kernel, r, frames, spread, bits", [
    ("box", 1, 2, 1, 8), ("gaussian", 1, 3, 1, 16), ("gaussian", 2, 2, 3, 8), ("box", 0, 1, 2, 16), ("gaussian", 1, 2, 4, 8),
])
def test_the_specs_smoothing_formulas_are_the_viewers_smoothing(kernel, r, frames, spread, bits):
    rng = np.random.default_rng(spread * 10 + r)
    shape = (3, 4, 5)                                   # every cell within r of a face: the edges everywhere
    sm = Smoothing(r, frames, SmoothingKernel(kernel), spread)
    W = sum(spec_weights(kernel, frames)) * sum(spec_weights(kernel, 2 * r + 1)) ** 3
    assert W == sm.total_weight()
    top = (1 << bits) - 1
    layout = AtlasLayout(shape[2], shape[1], shape[0], bits)
    R = 5                                               # the restart: not a multiple of the spread
    planes = {R: rng.random(shape) < 0.4}
    history = SmoothingHistory(sm, planes[R], R)

    def plane_of(t):
        return planes[max(t, R)]                        # before the restart: the restart's plane at every age
    older = newer = spec_sums(plane_of, R, r, frames, kernel, shape)
    published = R
    for T in range(R + 1, R + 3 * spread + 3):
        planes[T] = rng.random(shape) < 0.4
        history.push(planes[T], T)
        if spread > 1:
            s = T - (spread - 1)
            if s > R and s % spread == 0:               # the snapshot of s is finished at s + n − 1
                older, newer, published = newer, spec_sums(plane_of, s, r, frames, kernel, shape), T
            m = min(T - published, spread - 1)
            want = ((older * (spread - 1 - m) + newer * (m + 1)) * top + (W * spread) // 2) // (W * spread)
        else:
            want = (spec_sums(plane_of, T, r, frames, kernel, shape) * top + W // 2) // W
        got = layout.unpack(history.atlas(layout)).astype(np.int64)
        assert np.array_equal(got, want.astype(np.int64)), f"tick {T}"


def test_the_specs_example_total():
    assert Smoothing(1, 2, SmoothingKernel.GAUSSIAN).total_weight() == (1 + 1) * (1 + 2 + 1) ** 3 == 128


def spec_limit(num: int, den: int, M: int = 10**6):
    """proto/README.md's wind pseudocode ("Wind shifts"), line for line."""
    from fractions import Fraction

    if den <= M:
        return Fraction(num, den)
    p0, q0, p1, q1 = 0, 1, 1, 0
    n, d = num, den
    while True:
        a = n // d
        q2 = q0 + a * q1
        if q2 > M:
            break
        p0, q0, p1, q1 = p1, q1, p0 + a * p1, q2
        n, d = d, n - a * d
    k = (M - q0) // q1
    b1, b2 = Fraction(p0 + k * p1, q0 + k * q1), Fraction(p1, q1)
    v = Fraction(num, den)
    return b2 if abs(b2 - v) <= abs(b1 - v) else b1


def test_the_specs_wind_speeds_are_the_servers():
    from flatcloud.proto.wind import speed_fraction

    rng = np.random.default_rng(3)
    speeds = [0.5, -0.25, 1 / 3, 2.25, -7.75, 0.1, 1e-7, -1e-7, 123.456, 0.0, -0.0, 64.0]
    speeds += [float(x) for x in rng.uniform(-64, 64, 5000)] + [float(x) for x in rng.uniform(-1e-5, 1e-5, 500)]
    for v in speeds:
        assert spec_limit(*v.as_integer_ratio()) == speed_fraction(v), v
