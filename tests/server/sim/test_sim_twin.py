"""The NumPy twins state the rules (server/sim/twin.py: the automaton; proto/smoothing.py: the
smoothing and the atlas); these tests check them against hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest

from flatcloud.proto import smoothing as smooth
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.smoothing import Smoothing, SmoothingKernel
from flatcloud.server.sim import twin as ref
from flatcloud.server.sim import supply
from flatcloud.server.sim.rng import Purpose, cell_random, lowbias32, tick_keys


def one_hot(shape, at):
    a = np.zeros(shape, dtype=bool)
    a[at] = True
    return a


def test_f_act_is_the_eleven_cell_neighbourhood_growing_upward():
    shape = (7, 7, 7)
    f = ref.f_act(one_hot(shape, (3, 3, 3)))
    # a cell sees act in its neighbour n: the set of cells that see (3,3,3)
    # is (3,3,3) minus each offset in the neighbourhood.
    offsets = [(0, 0, 1), (0, 0, -1), (0, 0, 2), (0, 0, -2), (0, 1, 0), (0, -1, 0), (0, 2, 0), (0, -2, 0), (1, 0, 0), (-1, 0, 0), (-2, 0, 0)]
    expected = np.zeros(shape, dtype=bool)
    for dk, dj, di in offsets:            # neighbour (i+di, j+dj, k+dk) with dk in {-2,-1,+1}
        expected[3 - dk, 3 - dj, 3 - di] = True
    assert np.array_equal(f, expected)
    assert f[5, 3, 3] and not f[1, 3, 3]   # k-2 is a neighbour, k+2 is not: act at k=3 reaches k=5, not k=1


def test_growth_rules_on_a_worked_case():
    shape = (5, 5, 5)
    hum = np.ones(shape, dtype=bool)
    act = one_hot(shape, (2, 2, 2))
    cld = np.zeros(shape, dtype=bool)
    h2, a2, c2 = ref.growth(hum, act, cld)
    assert np.array_equal(c2, act)                     # cld' = cld | act
    assert not h2[2, 2, 2] and h2.sum() == hum.sum() - 1   # hum' = hum & ~act
    assert np.array_equal(a2, ref.f_act(act) & ~act)   # act' = ~act & hum & f_act
    assert a2.sum() == 11
    # no vapour: nothing activates
    assert not ref.growth(np.zeros(shape, bool), act, cld)[1].any()


def test_outside_cells_count_as_zero():
    shape = (1, 1, 4)
    act = one_hot(shape, (0, 0, 0))
    f = ref.f_act(act)
    assert f.tolist() == [[[False, True, True, False]]]


def test_wind_moves_layers_past_the_edge_and_lets_zeros_in():
    field = np.zeros((3, 2, 6), dtype=bool)
    field[:, :, 4:] = True
    out = ref.wind(field, np.array([0, 1, -5]))
    assert np.array_equal(out[0], field[0])
    assert out[1].tolist() == [[False, False, False, False, False, True]] * 2
    assert out[2].tolist() == [[True] + [False] * 5] * 2    # 5 toward -x: cell 4 leaves, cell 5 lands on 0
    out = ref.wind(field, np.array([0, 7, -4]))
    assert not out[1].any() and out[2].tolist() == [[True, True, False, False, False, False]] * 2


def test_hash_matches_the_scalar_definition_and_keys_separate_streams():
    cells = np.arange(1000, dtype=np.uint32)
    keys = tick_keys(7, 3, Purpose.EXTINCTION)
    got = cell_random(keys, cells)
    want = [lowbias32(lowbias32(int(c) ^ keys[0]) ^ keys[1]) for c in cells]
    assert got.tolist() == want
    streams = {tick_keys(s, t, p) for s in (0, 7, 2**40) for t in (0, 1, 2**33) for p in Purpose}
    assert len(streams) == 27


def test_draws_are_uniform_and_independent_per_cell():
    d = ref.draws(7, 0, Purpose.SUPPLY_HUM, (64, 64, 64)).astype(np.float64) / 2**24
    counts = np.histogram(d, bins=16, range=(0, 1))[0]
    expected = d.size / 16
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < 40                                          # 15 dof: p ~ 5e-4
    flat = d.ravel()
    assert abs(np.corrcoef(flat[:-1], flat[1:])[0, 1]) < 0.01   # neighbours (the public code's per-byte bug would fail this)
    bits = ref.draws(7, 0, Purpose.SUPPLY_HUM, (32768,)) < (1 << 23)   # p = 0.5
    assert abs(np.corrcoef(bits[:-1], bits[1:])[0, 1]) < 0.03
    e = ref.draws(7, 1, Purpose.SUPPLY_HUM, (64, 64, 64)).astype(np.float64) / 2**24
    assert abs(np.corrcoef(flat, e.ravel())[0, 1]) < 0.01     # ticks independent


@pytest.mark.parametrize("p", [0.0, 0.01, 0.25, 0.5, 1.0])
def test_extinction_and_supply_fire_with_their_probability(p):
    shape = (32, 32, 64)
    thr = np.full(shape, round(p * 2**24), dtype=np.uint32)
    cld = ref.extinction(np.ones(shape, bool), thr, seed=3, tick=5)
    assert abs((1 - cld.mean()) - p) < 0.01
    hum, act = ref.supply(np.zeros(shape, bool), np.zeros(shape, bool), thr, thr, seed=3, tick=5)
    assert abs(hum.mean() - p) < 0.01 and abs(act.mean() - p) < 0.01
    if 0 < p < 1:
        assert not np.array_equal(hum, act)   # independent streams


def test_skip_sampled_supply_fires_each_cell_with_its_own_probability():
    """Within a word the cells have different p: each position fires with its p, independently of its neighbours."""
    p_row = np.array([0.0, 0.002, 0.5, 0.02, 1.0, 0.2, 0.0, 0.7] * 4 + [0.1, 0.3, 0.05])   # 35 cells: a partial word
    shape = (16, 256, p_row.size)
    thr = np.broadcast_to(np.rint(p_row * 2**24).astype(np.uint32), shape).copy()
    fired = np.stack([ref.supply_variable(np.zeros(shape, bool), thr, 5, t, Purpose.SUPPLY_HUM) for t in range(6)])
    rate = fired.reshape(-1, p_row.size).mean(axis=0)
    n = fired.size / p_row.size
    assert np.all(np.abs(rate - p_row) <= 5 * np.sqrt(p_row * (1 - p_row) / n) + 1e-9), (rate, p_row)
    a, b = fired[..., 2].ravel(), fired[..., 3].ravel()      # neighbours in a word: independent
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.03
    assert abs(np.corrcoef(fired[..., 2].ravel(), fired[..., 7].ravel())[0, 1]) < 0.03


def test_supply_tables_word_and_first_hit_thresholds():
    thr = np.zeros((1, 1, 40), np.uint32)
    thr[0, 0, 3] = 1 << 23                                   # p = 1/2 in word 0, nothing else
    thr[0, 0, 33] = 1 << 24                                  # p = 1 in word 1
    word, first = supply.supply_tables(thr)
    assert word.tolist() == [[[1 << 23, 1 << 24]]]
    assert first[0, 0, 3] == 1 << 24 and first[0, 0, 33] == 1 << 24     # given a hit in the word, it is this cell
    assert first.sum() == 2 << 24


@pytest.mark.parametrize("nx", [70, 64, 5])
def test_supply_profiles_hold_exactly_the_supply_tables(nx):
    """Uniform words (one threshold, full or a row's partial last word) share a profile; the others have their own."""
    shape = (4, 5, nx)
    thr = np.full(shape, 1 << 14, np.uint32)                 # a background every word shares
    thr[1, 2, 3] = 1 << 20                                   # one word that mixes two values
    thr[2, :, :] = 0                                         # a layer that never fires: no profile
    thr[3, 4, :] = 1 << 22                                   # a row of another uniform value
    words, profiles = supply.supply_profiles(thr)
    q, first, cell = ref.profile_thresholds(words, profiles, nx)
    word_thr, first_thr = supply.supply_tables(thr)
    assert np.array_equal(q, word_thr) and np.array_equal(first, first_thr) and np.array_equal(cell, thr)
    nxw = -(-nx // 32)
    kinds = 2 if nx % 32 == 0 or nx < 32 else 4             # (value, cells) pairs: partial last words are their own kind
    assert len(profiles) == kinds + 1                        # ... plus the mixed word
    assert words[2, ..., 1].tolist() == [[0] * nxw] * 5 and not words[2, ..., 0].any()
    if nx % 32:                                              # a row's last word reads 0 past NX
        last = profiles[np.unique(words[words[..., -1, 0] > 0][:, -1, 1])].reshape(-1, 2, 32)
        assert len(last) and not last[:, :, nx % 32:].any() and last[:, 1, : nx % 32].all()


@pytest.mark.parametrize("kernel", ["box", "gaussian"])
def test_smoothing_preserves_mass_and_spreads_a_point(kernel):
    sm = Smoothing(radius=2, frames=3, kernel=SmoothingKernel(kernel))
    cld = one_hot((9, 9, 9), (4, 4, 4))
    sums = smooth.smoothing_sums([cld, cld, np.zeros_like(cld)], sm)
    wt, ws = sm.temporal_weights(), sm.spatial_weights()
    assert sums.sum() == (wt[0] + wt[1]) * ws.sum() ** 3
    assert sums[4, 4, 4] == (wt[0] + wt[1]) * ws[2] ** 3
    assert sums[4, 4, 6] == (wt[0] + wt[1]) * ws[2] ** 2 * ws[0]
    assert sums[4, 4, 7] == 0
    density = smooth.density_from_sums(sums, sm.total_weight())
    assert density.dtype == np.float32 and 0 <= density.min() and density.max() <= 1


def test_full_cloud_is_density_one_inside_and_fades_at_the_border():
    sm = Smoothing(radius=1, frames=2)
    cld = np.ones((5, 6, 7), dtype=bool)
    d = smooth.density_from_sums(smooth.smoothing_sums([cld, cld], sm), sm.total_weight())
    assert d[2, 3, 3] == 1.0
    assert d[0, 0, 0] == pytest.approx(8 / 27)


@pytest.mark.parametrize("bits", [8, 16])
def test_quantise_rounds_to_nearest_in_integers(bits):
    layout = AtlasLayout(3, 1, 1, bits)
    q = smooth.quantise(np.array([0, 27, 54, 13, 14], dtype=np.uint32), 54, layout)
    m = layout.max_value
    assert q.dtype == layout.dtype
    assert q.tolist() == [0, round(m / 2 + 1e-9), m, int(13 * m / 54 + 0.5), int(14 * m / 54 + 0.5)]


@pytest.mark.parametrize("nz, rows, cols", [(1, 1, 1), (2, 1, 2), (3, 1, 3), (4, 2, 2), (5, 2, 3), (20, 4, 5), (32, 5, 7), (128, 11, 12)])
def test_atlas_layout_grid(nz, rows, cols):
    layout = AtlasLayout(3, 2, nz)
    assert (layout.rows, layout.cols) == (rows, cols)
    vol = np.arange(3 * 2 * nz, dtype=np.uint16).reshape(nz, 2, 3)
    atlas = layout.pack(vol)
    assert atlas.shape == (rows * 2, cols * 3)
    for z in range(nz):
        r, c = layout.tile_origin(z)
        assert (r, c) == ((z // cols) * 2, (z % cols) * 3)
        assert np.array_equal(atlas[r:r + 2, c:c + 3], vol[z])
    assert np.array_equal(layout.unpack(atlas), vol)
    assert atlas.sum() == vol.sum()   # unused tiles are zero


def test_atlas_layout_refuses_bad_input():
    with pytest.raises(ValueError, match="8 or 16"):
        AtlasLayout(2, 2, 2, bits=12)
    with pytest.raises(ValueError, match="at least 1x1x1"):
        AtlasLayout(0, 2, 2)
    with pytest.raises(ValueError, match="does not match"):
        AtlasLayout(2, 2, 2).pack(np.zeros((2, 2, 3)))
    with pytest.raises(IndexError):
        AtlasLayout(2, 2, 2).tile_origin(2)


def test_spread_smoothing_blends_the_last_two_snapshots():
    from helpers import make_scene, random_state
    from flatcloud.server.sim.twin import ReferenceSimulation

    n = 3
    plain = make_scene((30, 6, 4), effects=["wind", "smoothing"], wind=(1.0,), frames=2)
    spread = make_scene((30, 6, 4), effects=["wind", "smoothing"], wind=(1.0,), frames=2, spread=n)
    start = random_state(plain.shape, seed=4)
    a, b = ReferenceSimulation(plain, start), ReferenceSimulation(spread, start)
    sums = {0: a.smoothing.sums()[0]}
    total = plain.smoothing.total_weight()
    for t in range(1, 13):
        a.step()
        b.step()
        sums[t] = a.smoothing.sums()[0]
        finished = [s for s in range(n, t - n + 2) if s % n == 0]       # snapshots done by tick t
        newer = finished[-1] if finished else 0
        older = finished[-2] if len(finished) > 1 else 0
        m = t - (newer + n - 1) if finished else n - 1
        want = smooth.quantise(sums[older] * (n - 1 - m) + sums[newer] * (m + 1), total * n, plain.layout)
        assert np.array_equal(b.atlas(), plain.layout.pack(want)), t


@pytest.mark.parametrize("spread", [1, 3])
def test_smoothing_history_needs_only_the_cld_planes(spread):
    """What a viewer will run: proto's SmoothingHistory fed nothing but each tick's cld
    reproduces the server twin's atlas, from a start off a multiple of spread."""
    from helpers import make_scene, random_state
    from flatcloud.server.sim.twin import ReferenceSimulation

    scene = make_scene((21, 9, 6), radius=1, frames=2, kernel="gaussian", spread=spread)
    start = random_state(scene.shape, seed=11, tick=4)
    sim = ReferenceSimulation(scene, start)
    viewer = smooth.SmoothingHistory(scene.smoothing, start.cld, start.tick)
    for _ in range(3 * spread + 2):
        sim.step()
        viewer.push(sim.state().cld, sim.tick)
        assert np.array_equal(viewer.atlas(scene.layout), sim.atlas()), sim.tick
        assert np.array_equal(viewer.density(), sim.density()), sim.tick
