"""The viewer's GL smoothing (client/gl_smoothing.py, kernels/glsl/smoothing.glsl) against its NumPy twin, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import make_scene, random_state

from flatcloud.client.gl_smoothing import MAX_TOTAL_WEIGHT, GLSmoothing, gl_quantise
from flatcloud.core.errors import BadInput
from flatcloud.proto import bitplanes
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.smoothing import Smoothing, SmoothingHistory, SmoothingKernel

BOX, GAUSS = SmoothingKernel.BOX, SmoothingKernel.GAUSSIAN


def reference_quantise(s: int, total: int, bits: int) -> int:
    return (s * ((1 << bits) - 1) + total // 2) // total


# -- the quantisation, alone ------------------------------------------------------------

def quantise_cases(seed: int, bits: int) -> tuple[np.ndarray, np.ndarray]:
    """(sum, total) pairs at the edges: extreme totals, sums at 0, 1, total and next to every rounding step probed."""
    rng = np.random.default_rng(seed)
    mx = (1 << bits) - 1
    totals = [1, 2, 3, 5, 254, 255, 256, 257, 65535, 65536, 65537, (1 << 24) - 1, 1 << 24, (1 << 24) + 1, 78608,
              (1 << 31) - 1, 1 << 31, (1 << 31) + 1, 3 << 30, (1 << 32) - 3, (1 << 32) - 2, (1 << 32) - 1]
    totals += [int(x) for x in np.exp(rng.uniform(0, np.log(2.0 ** 32 - 1), 60))]
    sums, tots = [], []
    for t in totals:
        h = t // 2
        cand = {0, 1, 2, h - 1, h, h + 1, t - 2, t - 1, t}
        for k in rng.integers(0, mx + 1, 24):
            # the smallest s whose quotient reaches k, and its neighbours: where rounding turns
            s_k = max(0, -(-(int(k) * t - h) // mx))
            cand |= {s_k - 1, s_k, s_k + 1}
        cand |= {int(x) for x in rng.integers(0, t + 1, 16, dtype=np.uint64)}
        for s in sorted(c for c in cand if 0 <= c <= t):
            sums.append(s)
            tots.append(t)
    return np.array(sums, np.uint64), np.array(tots, np.uint64)


@pytest.mark.parametrize("bits", [8, 16])
def test_quantise_is_exact_at_extreme_weights(gl, bits):
    sums, totals = quantise_cases(bits, bits)
    got = gl_quantise(gl, sums, totals, bits)
    want = np.array([reference_quantise(int(s), int(t), bits) for s, t in zip(sums, totals)], np.uint64)
    bad = np.flatnonzero(got != want)
    assert not bad.size, [(int(sums[i]), int(totals[i]), int(got[i]), int(want[i])) for i in bad[:10]]
    assert (got[sums == totals] == (1 << bits) - 1).all() and (got[sums == 0] == 0).all()


def test_quantise_refuses_what_the_atlas_passes_never_see(gl):
    with pytest.raises(BadInput, match="at most its total"):
        gl_quantise(gl, [5], [4], 8)
    with pytest.raises(BadInput, match="2\\^32"):
        gl_quantise(gl, [0], [MAX_TOTAL_WEIGHT], 8)


# -- against SmoothingHistory -----------------------------------------------------------

def random_planes(rng, shape, count):
    """Cloud fields with clumps and noise, their density varying from tick to tick."""
    out = []
    for _ in range(count):
        p = rng.uniform(0.05, 0.6)
        out.append(rng.random(shape) < p)
    return out


def check_sequence(ctx, layout, smoothing, planes, ticks, restart_at=(), as_words=True):
    """Push ``planes`` at ``ticks`` into both; atlas and changed slices must match after every tick."""
    ref = SmoothingHistory(smoothing, planes[0], ticks[0])
    gls = GLSmoothing(ctx, layout, smoothing, bitplanes.pack(planes[0]), ticks[0])
    try:
        prev = ref.atlas(layout)
        assert np.array_equal(gls.atlas(), prev), "after the restart"
        assert gls.changed_tiles() == tuple(range(layout.nz))
        for plane, tick in zip(planes[1:], ticks[1:]):
            arg = bitplanes.pack(plane) if as_words else plane
            if tick in restart_at:
                ref.restart(plane, tick)
                gls.restart(arg, tick)
            else:
                ref.push(plane, tick)
                gls.push(arg, tick)
            want = ref.atlas(layout)
            got = gls.atlas()
            assert np.array_equal(got, want), f"tick {tick}: {int((got != want).sum())} texels differ"
            changed = gls.changed_tiles()
            if tick in restart_at:
                assert changed == tuple(range(layout.nz))
            else:
                differ = (layout.unpack(prev) != layout.unpack(want)).reshape(layout.nz, -1).any(axis=1)
                assert changed == tuple(np.flatnonzero(differ)), f"tick {tick}"
            prev = want
        assert gls.tick == ticks[-1]
        # the renderer's texture: float32(q) / float32(max), bit for bit what Renderer.upload_atlas writes
        h, w = layout.shape
        density = np.frombuffer(gls.density.read(), np.float32).reshape(h, w)
        assert np.array_equal(density.view(np.uint32),
                              (prev.astype(np.float32) / np.float32(layout.max_value)).view(np.uint32))
    finally:
        gls.release()


# Sampled settings (box and gaussian, r 0..8, frames 1..16, 8 and 16 bit, odd sizes): each compiles its programs,
# so the list is short; every weight total stays under 2^32 as the scene format demands.
CASES = [
    ((37, 19, 5), Smoothing(1, 2, BOX), 8),
    ((37, 19, 5), Smoothing(1, 3, GAUSS), 16),
    ((37, 19, 5), None, 8),
    ((37, 19, 5), None, 16),
    ((1, 1, 1), Smoothing(2, 4, GAUSS), 8),
    ((1, 1, 1), None, 16),
    ((33, 7, 2), Smoothing(8, 16, BOX), 16),           # nz < 3, radius past every edge, box total 78608
    ((70, 3, 1), Smoothing(0, 1, BOX), 8),              # r 0, frames 1: the atlas is cld · max
    ((20, 11, 9), Smoothing(0, 16, GAUSS), 8),          # total 2^15 in time alone
    ((31, 9, 4), Smoothing(5, 2, GAUSS), 16),          # total 2^31: past 32 bits in sum · max
    ((31, 9, 4), Smoothing(3, 14, GAUSS), 8),          # total 2^31
    ((40, 6, 10), Smoothing(4, 7, BOX), 16),
]


@pytest.mark.parametrize("size, smoothing, bits", CASES)
def test_matches_smoothing_history_on_random_planes(gl, size, smoothing, bits):
    layout = AtlasLayout(*size, bits)
    rng = np.random.default_rng(sum(size) + bits)
    shape = (size[2], size[1], size[0])
    ticks = list(range(3, 3 + 12))
    check_sequence(gl, layout, smoothing, random_planes(rng, shape, len(ticks)), ticks, restart_at={9})


def test_full_planes_reach_the_top_value_at_the_largest_total(gl):
    # every cell cloudy: every sum is the total itself, quantised to max exactly
    for smoothing in (Smoothing(5, 2, GAUSS), Smoothing(3, 14, GAUSS)):
        layout = AtlasLayout(9, 5, 3, 16)
        full = np.ones((3, 5, 9), bool)
        gls = GLSmoothing(gl, layout, smoothing, full, 0)
        ref = SmoothingHistory(smoothing, full, 0)
        assert np.array_equal(gls.atlas(), ref.atlas(layout))
        assert (layout.unpack(gls.atlas()) > 0).all()
        gls.release()


@pytest.mark.parametrize("size, smoothing, bits", [
    ((37, 19, 5), Smoothing(1, 2, BOX, spread=3), 8),
    ((37, 19, 5), Smoothing(2, 3, GAUSS, spread=4), 16),
    ((1, 1, 1), Smoothing(1, 1, BOX, spread=2), 8),
    ((25, 4, 2), Smoothing(1, 16, BOX, spread=16), 16),
    ((17, 6, 3), Smoothing(5, 1, GAUSS, spread=3), 16),   # total · spread = 3 · 2^30, not a power of two
])
def test_spread_matches_smoothing_history(gl, size, smoothing, bits):
    layout = AtlasLayout(*size, bits)
    rng = np.random.default_rng(smoothing.spread)
    shape = (size[2], size[1], size[0])
    n = 3 * smoothing.spread + 4
    ticks = list(range(5, 5 + n))          # the first restart is not on a multiple of spread
    check_sequence(gl, layout, smoothing, random_planes(rng, shape, n), ticks, restart_at={5 + n // 2}, as_words=False)


def test_ticks_need_not_be_consecutive(gl):
    # SmoothingHistory keeps planes by push, finishing spread snapshots by tick number: so does GLSmoothing
    layout = AtlasLayout(13, 6, 4)
    rng = np.random.default_rng(4)
    check_sequence(gl, layout, Smoothing(1, 3, BOX, spread=2), random_planes(rng, (4, 6, 13), 9), [0, 1, 2, 5, 6, 9, 10, 11, 14])


@pytest.mark.parametrize("size, radius, frames, kernel, spread, bits", [
    ((37, 19, 5), 1, 2, "box", 1, 8),
    ((37, 19, 5), 2, 3, "gaussian", 1, 16),
    ((32, 24, 6), 1, 2, "box", 3, 8),
])
def test_matches_the_server_atlas_on_real_planes(gl, runtime, size, radius, frames, kernel, spread, bits):
    from flatcloud.server.sim.pipeline import Pipeline

    scene = make_scene(size, radius=radius, frames=frames, kernel=kernel, spread=spread, bits=bits)
    pipe = Pipeline(scene, random_state(scene.shape, seed=radius + frames), runtime=runtime)
    layout = scene.layout
    gls = GLSmoothing(gl, layout, scene.smoothing, pipe.state().cld, pipe.tick)
    try:
        assert np.array_equal(gls.atlas(), pipe.atlas())
        for _ in range(3 * spread + 3):
            pipe.step()
            gls.push(bitplanes.pack(pipe.state().cld), pipe.tick)
            assert np.array_equal(gls.atlas(), pipe.atlas()), f"tick {pipe.tick}"
    finally:
        gls.release()


def test_smoothing_change_mid_stream_restarts_like_the_server(gl):
    layout = AtlasLayout(21, 8, 5, 8)
    rng = np.random.default_rng(8)
    planes = random_planes(rng, (5, 8, 21), 12)
    a, b = Smoothing(1, 2, BOX), Smoothing(2, 3, GAUSS, spread=2)
    ref = SmoothingHistory(a, planes[0], 0)
    gls = GLSmoothing(gl, layout, a, planes[0], 0)
    for t, plane in enumerate(planes[1:], start=1):
        if t == 5:
            ref = SmoothingHistory(b, plane, t)
            gls.configure(b, plane, t)
        elif t == 9:
            ref = SmoothingHistory(None, plane, t)
            gls.configure(None, plane, t)
        else:
            ref.push(plane, t)
            gls.push(plane, t)
        assert np.array_equal(gls.atlas(), ref.atlas(layout)), f"tick {t}"
    gls.release()


# -- the renderer's texture and bad input -------------------------------------------------

def test_writes_into_the_renderers_density_texture(gl):
    from flatcloud.client.renderer import Renderer

    layout = AtlasLayout(19, 7, 5)       # 2 x 3 tiles: one past nz, which must stay 0
    renderer = Renderer(layout, gl)
    renderer.upload_atlas(np.full(layout.shape, 200, np.uint8))      # stale contents the restart must overwrite
    rng = np.random.default_rng(2)
    plane = rng.random((5, 7, 19)) < 0.4
    gls = GLSmoothing(gl, layout, Smoothing(1, 2), plane, 0, density=renderer.density)
    assert gls.density is renderer.density
    want = SmoothingHistory(Smoothing(1, 2), plane, 0).atlas(layout)
    density = np.frombuffer(renderer.density.read(), np.float32).reshape(layout.shape)
    assert np.array_equal(density, want.astype(np.float32) / np.float32(255))
    gls.release()
    with pytest.raises(BadInput, match="density texture must be 57x14 with 1 float32 component, got 19x7"):
        GLSmoothing(gl, layout, None, density=gl.texture((19, 7), 1, dtype="f4"))


def test_bad_input_is_refused_and_changes_nothing(gl):
    layout = AtlasLayout(37, 3, 2)
    rng = np.random.default_rng(3)
    plane = rng.random((2, 3, 37)) < 0.5
    gls = GLSmoothing(gl, layout, Smoothing(1, 2), plane, 7)
    before = gls.atlas()
    words = bitplanes.pack(plane)
    dirty = words.copy()
    dirty[0, 0, -1] |= np.uint32(1 << 31)                    # a padding bit past x = 37
    bad = [
        (dirty, "padding must be 0"),
        (words[:, :, :1], "packed words"),
        (np.full((2, 3, 37), 2, np.uint8), "0/1 field"),
        (words.astype(np.int64), "packed words"),
        (b"\0" * 7, "48 bytes, got 7"),
    ]
    for cld, message in bad:
        with pytest.raises(BadInput, match=message):
            gls.push(cld, 8)
        with pytest.raises(BadInput, match=message):
            gls.restart(cld, 8)
    with pytest.raises(BadInput, match="32-bit limit"):
        gls.configure(Smoothing(3, 15, GAUSS), plane, 8)     # 2^18 · 2^14 = 2^32
    assert gls.tick == 7 and gls.smoothing == Smoothing(1, 2)
    assert np.array_equal(gls.atlas(), before)
    gls.push(words.tobytes(), 8)                             # raw little-endian words are fine
    ref = SmoothingHistory(Smoothing(1, 2), plane, 7)
    ref.push(plane, 8)
    assert np.array_equal(gls.atlas(), ref.atlas(layout))
    gls.release()


def test_bench_gl_smoothing_runs_exact_on_a_small_scene(tmp_path, capsys):
    import json
    import re

    from flatcloud.commands import main
    from flatcloud.server.sim.scene import default_scene_text

    scene = tmp_path / "small.toml"
    scene.write_text(re.sub(r"(?m)^size = \[64, 64, 32\]", "size = [40, 40, 12]", default_scene_text()))
    out = tmp_path / "gl.json"
    assert main(["bench", "gl-smoothing", str(scene), "--warmup", "3", "--ticks", "3", "--repeats", "1", "--out", str(out)]) == 0
    (row,) = json.loads(out.read_text())["results"]
    assert row["size"] == [40, 40, 12] and row["exact"] is True
    assert row["gl_ms"] > 0 and row["numpy_ms"] > 0 and row["light_pass_ms"] > 0
    assert "small.toml" in capsys.readouterr().out
