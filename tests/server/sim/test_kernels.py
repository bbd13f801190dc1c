"""Every OpenCL kernel against its NumPy twin: bit-exact for the automaton and the atlas.

Density (float32) is stated to agree within DENSITY_TOLERANCE; both sides
compute float(sum) * float32(1/total), so on IEEE devices it is exact.
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pytest

from helpers import compare, make_scene, random_state
from flatcloud.server.sim.pipeline import Pipeline
from flatcloud.server.sim.scene import Effect, Ellipsoid
from flatcloud.server.sim.twin import ReferenceSimulation
from flatcloud.server.sim.state import CloudState


SIZES = [(37, 19, 5), (1, 1, 1), (33, 2, 2), (64, 8, 3), (5, 40, 1), (65, 3, 4), (32, 32, 32)]


def run_both(scene, state=None, ticks=6, runtime=None, check_every_tick=True):
    dev, cpu = Pipeline(scene, state, runtime=runtime), ReferenceSimulation(scene, state)
    for t in range(ticks):
        dev.step()
        cpu.step()
        if check_every_tick or t == ticks - 1:
            compare(dev, cpu)
    return dev, cpu


@pytest.mark.parametrize("size", SIZES, ids=lambda s: "x".join(map(str, s)))
def test_full_tick_matches_reference_on_odd_sizes(runtime, size):
    scene = make_scene(size)
    run_both(scene, random_state(scene.shape, seed=sum(size)), ticks=5, runtime=runtime)


@pytest.mark.parametrize("effect", list(Effect), ids=lambda e: e.value)
def test_each_effect_alone_matches_reference(runtime, effect):
    scene = make_scene((37, 19, 5), effects=[effect])
    run_both(scene, random_state(scene.shape, seed=3), ticks=4, runtime=runtime)


@pytest.mark.parametrize("wind", [(1,), (31,), (32,), (33,), (-1,), (-33,), (70,), (-70,), (0.5, -0.25, 1 / 3, 2.5, -7.75)],
                         ids=str)
def test_wind_past_the_edge_and_across_words(runtime, wind):
    scene = make_scene((70, 3, 5), effects=["wind"], wind=wind)
    run_both(scene, random_state(scene.shape, seed=5, density=(0.5, 0.5, 0.5)), ticks=4, runtime=runtime)


@pytest.mark.parametrize("radius, frames, kernel", [(0, 1, "box"), (1, 1, "box"), (2, 3, "box"), (3, 5, "gaussian"), (1, 2, "gaussian"),
                                                    (8, 16, "box"), (4, 8, "gaussian")])
@pytest.mark.parametrize("bits", [8, 16])
def test_smoothing_and_atlas_match_reference(runtime, radius, frames, kernel, bits):
    scene = make_scene((37, 19, 5), radius=radius, frames=frames, kernel=kernel, bits=bits)
    run_both(scene, random_state(scene.shape, seed=radius + frames), ticks=frames + 2, runtime=runtime, check_every_tick=False)


def test_supply_only_inside_a_corner_ellipsoid(runtime):
    # background 0: supply launches only over the ellipsoid's bounding box
    e = Ellipsoid(center=(60, 17, 4), radii=(9, 3, 2), p_ext=0.0, p_hum=0.6, p_act=0.3)
    scene = make_scene((65, 19, 6), p_ext=0.0, p_hum=0.0, p_act=0.0, ellipsoids=(e,))
    dev, cpu = run_both(scene, ticks=6, runtime=runtime)
    assert dev.state().hum[:, :, :48].sum() == 0 and dev.state().cld.any()


def test_saturated_probabilities(runtime):
    e = Ellipsoid(center=(5, 5, 2), radii=(3, 3, 2), p_ext=0.0, p_hum=1.0, p_act=1.0)
    scene = make_scene((11, 11, 5), p_ext=1.0, p_hum=1.0, p_act=1.0, ellipsoids=(e,))
    run_both(scene, random_state(scene.shape), ticks=3, runtime=runtime)


def test_long_run_stays_exact(runtime):
    scene = make_scene((40, 24, 12))
    run_both(scene, ticks=60, runtime=runtime, check_every_tick=False)


@pytest.mark.parametrize("size, radius, frames, spread", [
    ((37, 19, 5), 1, 2, 2), ((37, 19, 5), 2, 3, 3), ((20, 7, 12), 1, 1, 4), ((9, 9, 1), 1, 2, 3), ((16, 4, 2), 0, 1, 5),
    ((33, 5, 16), 3, 2, 16),
])
def test_spread_smoothing_matches_reference_every_tick(runtime, size, radius, frames, spread):
    scene = make_scene(size, radius=radius, frames=frames, spread=spread)
    run_both(scene, random_state(scene.shape, seed=spread), ticks=3 * spread + 2, runtime=runtime)


def test_spread_smoothing_from_a_state_not_on_a_multiple(runtime):
    scene = make_scene((21, 11, 6), spread=4)
    run_both(scene, random_state(scene.shape, seed=9, tick=5), ticks=12, runtime=runtime)


# -- every window shape, both kernels, both atlas depths, each width of the sums between passes --------

_WINDOWS = [(0, 1, "box"), (1, 2, "box"), (2, 4, "box"), (3, 7, "box"), (8, 16, "box"), (5, 1, "box"),
            (0, 3, "gaussian"), (1, 2, "gaussian"), (2, 9, "gaussian"), (4, 8, "gaussian"), (5, 2, "gaussian")]


@pytest.mark.parametrize("radius, frames, kernel", _WINDOWS, ids=lambda v: str(v))
@pytest.mark.parametrize("bits", [8, 16])
def test_smoothing_of_every_window_matches_reference(runtime, radius, frames, kernel, bits):
    # odd sizes: rows of one word and a few cells past it, fewer layers than taps
    size = (35, 11, 3) if radius % 2 else (66, 5, 9)
    scene = make_scene(size, effects=["growth", "extinction", "supply", "smoothing"], radius=radius, frames=frames, kernel=kernel, bits=bits)
    dev, _ = run_both(scene, random_state(scene.shape, seed=radius * 17 + frames), ticks=frames + 1, runtime=runtime,
                      check_every_tick=False)
    total = scene.smoothing.total_weight()
    assert dev.smoothing.sum_size == (1 if total < 1 << 8 else 2 if total < 1 << 16 else 4)


@pytest.mark.parametrize("size", [(1, 1, 1), (33, 1, 17), (31, 23, 1), (97, 3, 2)], ids=lambda s: "x".join(map(str, s)))
def test_smoothing_on_degenerate_grids(runtime, size):
    scene = make_scene(size, radius=3, frames=3, kernel="gaussian")
    run_both(scene, random_state(scene.shape, seed=7), ticks=4, runtime=runtime)


@pytest.mark.parametrize("radius, frames, kernel, spread", [(8, 16, "box", 2), (0, 1, "gaussian", 3), (2, 9, "gaussian", 4), (1, 2, "box", 7)])
@pytest.mark.parametrize("bits", [8, 16])
def test_spread_smoothing_of_every_window_matches_reference(runtime, radius, frames, kernel, spread, bits):
    scene = make_scene((37, 7, 13), radius=radius, frames=frames, kernel=kernel, spread=spread, bits=bits)
    run_both(scene, random_state(scene.shape, seed=spread), ticks=2 * spread + 2, runtime=runtime)


@pytest.mark.parametrize("tables", ["cells", "profiles"])
@pytest.mark.parametrize("nx", [70, 32, 5])
def test_supply_kernel_skip_samples_exactly_as_the_twin(runtime, nx, tables):
    """Words whose cells mix p = 0, small, large and 1 (a partial last word too), and uniform words
    (one background p, a row of p = 0.4): the device fires the same cells, from either table layout."""
    from flatcloud.proto import bitplanes
    from flatcloud.server.sim.rng import Purpose, tick_keys
    from flatcloud.server.sim.scene import THRESHOLD_ONE
    from flatcloud.server.sim.twin import supply_variable
    from flatcloud.server.sim.supply import supply_profiles, supply_tables, word_keys

    shape = (4, 6, nx)
    rng = np.random.default_rng(nx)
    p = rng.choice([0.0, 0.001, 0.05, 0.4, 0.97, 1.0], size=shape, p=[0.3, 0.2, 0.2, 0.15, 0.1, 0.05])
    p[0] = 0.0                                            # a layer that never fires
    p[3] = 0.03                                           # uniform words: they share one profile
    p[3, 2] = 0.4
    thr = np.rint(p * THRESHOLD_ONE).astype(np.uint32)
    nz, ny, _ = shape
    nxw = bitplanes.words_per_row(nx)
    k = runtime.kernels("automaton.cl", dict(NX=nx, NY=ny, NZ=nz, NXW=nxw, LAST_MASK=f"{bitplanes.last_word_mask(nx):#x}u"),
                        {name: (nxw, ny, nz) for name in ("supply", "supply_profiles")}, 4 * 32 * nxw * ny * nz + 4096)
    for tick in range(4):
        start = rng.random(shape) < 0.2
        plane = runtime.upload(bitplanes.pack(start))
        keys = tick_keys(99, tick, Purpose.SUPPLY_ACT)
        if tables == "cells":
            kernel, bufs = k["supply"], [runtime.upload(t) for t in (*supply_tables(thr), thr)]
        else:
            words, profiles = supply_profiles(thr)
            kernel, bufs = k["supply_profiles"], [runtime.upload(t) for t in (words, profiles)]
        kernel(runtime.queue, (nxw, ny, nz), None, plane, *bufs, *(np.uint32(v) for v in (*keys, *word_keys(keys))))
        words = np.empty((nz, ny, nxw), np.uint32)
        cl.enqueue_copy(runtime.queue, words, plane)
        got, want = bitplanes.unpack(words, nx), supply_variable(start, thr, 99, tick, Purpose.SUPPLY_ACT)
        assert np.array_equal(got, want), f"tick {tick}: {np.count_nonzero(got != want)} cells differ"
        assert not (want[0] & ~start[0]).any() and (want | ~(p == 1.0)).all()


# -- the fused automaton (one pass a tick) against the twin: every subset of the effects ----------------
_AUTOMATON_EFFECTS = ("growth", "extinction", "supply", "wind")


def _effects_of(mask: int) -> list[str]:
    return [e for b, e in enumerate(_AUTOMATON_EFFECTS) if mask >> b & 1]


# every subset with the default supply layout; the old per-cell layout only where supply runs (it is all it changes)
_SUBSETS = [(mask, supply) for mask in range(1, 16) for supply in ("profiles", "cells")
            if supply == "profiles" or "supply" in _effects_of(mask)]


@pytest.mark.parametrize("mask, supply", _SUBSETS, ids=[f"{'+'.join(_effects_of(m))}-{s}" for m, s in _SUBSETS])
@pytest.mark.parametrize("size, wind", [((70, 9, 6), (0.5, -33, 1 / 3, 2.5, 0, 40)), ((33, 5, 4), (1,)), ((5, 7, 3), (-1, 0.25))],
                         ids=["70", "33", "5"])
@pytest.mark.parametrize("variant", ["fused", "words", "separate"])
def test_every_subset_of_the_automaton_matches_reference(runtime, monkeypatch, mask, size, wind, variant, supply):
    monkeypatch.setenv("FLATCLOUD_AUTOMATON", variant)
    monkeypatch.setenv("FLATCLOUD_SUPPLY", supply)
    effects = _effects_of(mask)
    e = Ellipsoid(center=(size[0] - 3, 2, 1), radii=(6, 3, 2), p_ext=0.3, p_hum=0.7, p_act=0.2)
    scene = make_scene(size, effects=effects, wind=wind, p_ext=0.2, p_hum=0.05, p_act=0.01, ellipsoids=(e,))
    dev, _ = run_both(scene, random_state(scene.shape, seed=mask, density=(0.3, 0.1, 0.5)), ticks=5, runtime=runtime)
    fused = dev.automaton.fused[False] is not None
    fusable = {"fused": {"growth", "extinction", "wind"}, "words": {"growth", "extinction"}, "separate": set()}[variant]
    assert fused == bool(fusable & set(effects))


@pytest.mark.parametrize("variant", ["fused", "words"])
def test_fused_growth_reaches_its_fixed_point_as_the_twin(runtime, monkeypatch, variant):
    monkeypatch.setenv("FLATCLOUD_AUTOMATON", variant)
    # vapour everywhere, one act cell, extinction and wind on: growth drops out of the fused launch mid-run
    scene = make_scene((45, 12, 6), effects=["growth", "extinction", "wind"], wind=(1, 0.5), p_ext=0.05, ellipsoids=())
    state = CloudState.empty(scene.shape)
    state.hum[:] = True
    state.act[3, 6, 40] = True
    dev, _ = run_both(scene, state, ticks=40, runtime=runtime, check_every_tick=False)
    assert dev.stats["growth"].skipped > 0 and dev.stats["automaton"].launches == 40
