"""The smoothing's fast paths against the NumPy twin: the swar temporal pass (2 or 4 sums in a
word), the quantisation as one 32-bit multiply, and the per-cell kernels they replace
(``FLATCLOUD_SMOOTHING=cell``), on grids whose rows are and are not whole words of lanes."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import compare, make_scene, random_state
from flatcloud.proto import limits
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.smoothing import QUANTISE_TABLE_MAX, Smoothing, SmoothingKernel, quantise, quantise_multiplier
from flatcloud.server.sim.pipeline import Pipeline
from flatcloud.server.sim.twin import ReferenceSimulation
from flatcloud.server.sim.smoothing import SMOOTHING_VARIANT_ENV, smoothing_variant, swar_lanes



def run_variant(monkeypatch, runtime, variant, scene, state, ticks):
    monkeypatch.setenv(SMOOTHING_VARIANT_ENV, variant)
    dev, cpu = Pipeline(scene, state, runtime=runtime), ReferenceSimulation(scene, state)
    for _ in range(ticks):
        dev.step()
        cpu.step()
        compare(dev, cpu)
    return dev


def expected_lanes(scene, variant):
    sum_size = dev_sum_size(scene)
    lanes = 4 // sum_size if sum_size < 4 else 1
    return lanes if variant == "swar" and scene.nx % lanes == 0 else 1


def dev_sum_size(scene):
    total = scene.smoothing.total_weight()
    return 1 if total < 1 << 8 and scene.smoothing.spread == 1 else 2 if total < 1 << 16 else 4


# (36, 5, 4): rows of 4 lanes, a partial last bit-plane word; (34, 3, 5): 2 lanes but not 4; (64, 4, 3): whole words;
# (35, 3, 3): no lanes fit, the per-cell kernel
_SIZES = [(36, 5, 4), (34, 3, 5), (64, 4, 3), (35, 3, 3)]
# radius 0 .. max, box and gaussian: uchar, ushort and uint sums
_WINDOWS = [(0, 1, "box"), (1, 2, "box"), (1, 3, "gaussian"), (2, 4, "gaussian"), (limits.MAX_SMOOTHING_RADIUS, 3, "box"),
            (limits.MAX_SMOOTHING_RADIUS, limits.MAX_SMOOTHING_FRAMES, "box"), (3, 5, "gaussian")]


@pytest.mark.parametrize("variant", ["swar", "cell"])
@pytest.mark.parametrize("size", _SIZES, ids=lambda s: "x".join(map(str, s)))
@pytest.mark.parametrize("radius, frames, kernel", _WINDOWS, ids=str)
@pytest.mark.parametrize("bits", [8, 16])
def test_each_variant_matches_the_twin(monkeypatch, runtime, variant, size, radius, frames, kernel, bits):
    scene = make_scene(size, radius=radius, frames=frames, kernel=kernel, bits=bits)
    if scene.smoothing.total_weight() >= limits.MAX_SMOOTHING_WEIGHT:
        pytest.skip("window over the scene limit")
    dev = run_variant(monkeypatch, runtime, variant, scene, random_state(scene.shape, seed=radius + frames + size[0]), ticks=frames + 1)
    assert dev.smoothing.lanes == expected_lanes(scene, variant)


@pytest.mark.parametrize("variant", ["swar", "cell"])
@pytest.mark.parametrize("size, radius, frames, spread", [((36, 5, 8), 1, 2, 2), ((34, 3, 9), 2, 3, 4), ((64, 2, 5), 0, 1, 3)])
def test_spread_variants_match_the_twin(monkeypatch, runtime, variant, size, radius, frames, spread):
    scene = make_scene(size, radius=radius, frames=frames, spread=spread)
    dev = run_variant(monkeypatch, runtime, variant, scene, random_state(scene.shape, seed=spread), ticks=2 * spread + 2)
    assert dev.smoothing.lanes == expected_lanes(scene, variant) and (variant == "cell" or dev.smoothing.lanes == 2)


def test_swar_lanes_rules():
    assert swar_lanes(64, 1, True) == 4 and swar_lanes(64, 2, True) == 2 and swar_lanes(64, 4, True) == 1
    assert swar_lanes(34, 1, True) == 1 and swar_lanes(34, 2, True) == 2      # a row must be whole words
    assert swar_lanes(64, 1, False) == 1                                      # lanes are elements only little-endian
    assert swar_lanes(64, 1, True, "cell") == 1


def test_unknown_variant_is_named(monkeypatch):
    monkeypatch.setenv(SMOOTHING_VARIANT_ENV, "tiles")
    with pytest.raises(ValueError, match="FLATCLOUD_SMOOTHING='tiles' is not a smoothing variant"):
        smoothing_variant()
    monkeypatch.setenv(SMOOTHING_VARIANT_ENV, "")
    assert smoothing_variant() == "swar"


def _division(sums, total, layout):
    return ((sums.astype(np.uint64) * np.uint64(layout.max_value) + np.uint64(total // 2)) // np.uint64(total)).astype(layout.dtype)


@pytest.mark.parametrize("bits", [8, 16])
def test_quantise_equals_the_division_for_every_sum(bits):
    layout = AtlasLayout(4, 4, 4, bits)
    windows = [Smoothing(r, f, k) for r in (0, 1, 2, 5, 8) for f in (1, 2, 3, 16) for k in SmoothingKernel]
    totals = sorted({sm.total_weight() for sm in windows if sm.total_weight() < limits.MAX_SMOOTHING_WEIGHT} | {1, 2, 3, 255, 256, 65535, 65536})
    used = 0
    for total in totals:
        if total > 4 * QUANTISE_TABLE_MAX:
            continue
        sums = np.arange(total + 1, dtype=np.uint32)
        assert np.array_equal(quantise(sums, total, layout), _division(sums, total, layout)), total
        magic = quantise_multiplier(total, layout.max_value)
        if magic is not None:
            used += 1
            mul, add, shift = magic
            assert total * mul + add < 1 << 32
    assert used >= 5     # the multiply is what most windows get
