"""proto/smoothing.py's fast NumPy forms (flat shifts along x, quantisation by one multiply)
against the plainest statement of the same sums: zero-padded windows in int64."""

from __future__ import annotations

import numpy as np
import pytest

from flatcloud.proto import limits
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.smoothing import Smoothing, SmoothingHistory, SmoothingKernel, quantise, smoothing_sums


def padded_sums(history, sm: Smoothing) -> np.ndarray:
    """Σ_t wt[t] Σ_xyz ws·ws·ws · cld, zero outside the grid, by padding and slicing (int64)."""
    r, wt, ws = sm.radius, sm.temporal_weights().astype(np.int64), sm.spatial_weights().astype(np.int64)
    s = sum(w * np.asarray(c, dtype=np.int64) for w, c in zip(wt, history))
    for axis in (2, 1, 0):
        n = s.shape[axis]
        pad = [(0, 0)] * 3
        pad[axis] = (r, r)
        p = np.pad(s, pad)
        s = sum(ws[o] * np.take(p, np.arange(o, o + n), axis=axis) for o in range(2 * r + 1))
    return s


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 3, 1), (3, 1, 2), (4, 5, 7), (3, 6, 33), (2, 2, 64)], ids=str)
@pytest.mark.parametrize("radius, frames, kernel", [(0, 1, "box"), (1, 2, "box"), (1, 3, "gaussian"), (2, 2, "gaussian"),
                                                    (3, 4, "box"), (limits.MAX_SMOOTHING_RADIUS, 2, "box"), (5, 2, "gaussian")], ids=str)
def test_sums_equal_the_padded_windows(shape, radius, frames, kernel):
    sm = Smoothing(radius, frames, SmoothingKernel(kernel))
    rng = np.random.default_rng(radius * 31 + frames + shape[2])
    history = [rng.random(shape) < 0.4 for _ in range(frames)]
    got = smoothing_sums(history, sm)
    assert got.dtype == np.uint32 and np.array_equal(got, padded_sums(history, sm))


@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("radius, frames, kernel", [(1, 2, "box"), (1, 3, "gaussian"), (8, 16, "box")], ids=str)
def test_atlas_quantises_as_the_division(bits, radius, frames, kernel):
    sm = Smoothing(radius, frames, SmoothingKernel(kernel))
    shape = (5, 9, 34)
    layout = AtlasLayout(shape[2], shape[1], shape[0], bits)
    rng = np.random.default_rng(bits + radius)
    history = [rng.random(shape) < 0.5 for _ in range(frames)]
    h = SmoothingHistory(sm, history[-1], 0)
    for t, cld in enumerate(history[-2::-1], start=1):
        h.push(cld, t)
    total = sm.total_weight()
    want = (padded_sums(history, sm) * layout.max_value + total // 2) // total
    assert np.array_equal(h.atlas(layout), layout.pack(want.astype(layout.dtype)))
    assert np.array_equal(quantise(np.arange(total + 1, dtype=np.uint32), total, layout),
                          ((np.arange(total + 1) * layout.max_value + total // 2) // total).astype(layout.dtype))


# -- slabs and packed planes: what bounds a viewer's memory must not change a texel ------------------------

@pytest.mark.parametrize("slab_cells", [1, 40, 10**9], ids=lambda n: f"slab{n}")
@pytest.mark.parametrize("radius, frames, kernel, spread", [(0, 1, "box", 1), (1, 2, "box", 1), (2, 3, "gaussian", 1),
                                                            (3, 2, "box", 3), (1, 2, "gaussian", 4)], ids=str)
def test_slabs_and_packed_planes_match_the_padded_windows(monkeypatch, slab_cells, radius, frames, kernel, spread):
    """The sums made a slab of layers at a time (halo included) from packed planes are the whole volume's, and
    the atlas placed slab by slab is the packed volume: with slabs of one layer, of a few, and of the whole grid."""
    import flatcloud.proto.smoothing as smoothing
    from flatcloud.proto import bitplanes

    monkeypatch.setattr(smoothing, "SLAB_CELLS", slab_cells)
    sm = Smoothing(radius, frames, SmoothingKernel(kernel), spread)
    shape = (11, 4, 37)
    if slab_cells < 10**9:
        assert len(smoothing.slabs(shape, radius)) > 1          # the case under test really is cut in slabs
    layout = AtlasLayout(shape[2], shape[1], shape[0])
    rng = np.random.default_rng(radius + 7 * spread + slab_cells % 97)
    planes = [rng.random(shape) < 0.4 for _ in range(frames + 2 * spread + 3)]     # oldest first
    dense = SmoothingHistory(sm, planes[0], 0)
    packed = SmoothingHistory(sm, bitplanes.pack(planes[0]), 0, nx=shape[2])
    for t, cld in enumerate(planes[1:], start=1):
        dense.push(cld, t)
        packed.push(bitplanes.pack(cld), t)
    newest = planes[::-1][:frames]
    assert np.array_equal(smoothing_sums(newest, sm), padded_sums(newest, sm))
    assert np.array_equal(smoothing_sums([bitplanes.pack(p) for p in newest], sm, nx=shape[2]), padded_sums(newest, sm))
    assert np.array_equal(packed.sums()[0], dense.sums()[0]) and packed.sums()[1] == dense.sums()[1]
    total = dense.total()
    want = ((dense.sums()[0].astype(np.int64) * layout.max_value + total // 2) // total).astype(layout.dtype)
    assert np.array_equal(packed.atlas(layout), layout.pack(want))
    assert np.array_equal(dense.atlas(layout), layout.pack(want))
