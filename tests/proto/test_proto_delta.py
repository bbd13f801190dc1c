"""Keyframe and delta payloads: exact round trips, wrapping differences, refusal before allocation."""

from __future__ import annotations

import numpy as np
import pytest
import zstandard

from flatcloud.proto import messages
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.delta import Compressor, apply_delta, atlas_hash, decode_keyframe, tile_bytes


@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("shape", [(1, 1, 1), (7, 5, 6), (64, 64, 32), (3, 9, 2)])
def test_delta_round_trip_is_exact(bits, shape):
    layout = AtlasLayout(*shape, bits=bits)
    rng = np.random.default_rng(sum(shape) + bits)
    top = layout.max_value
    base = layout.pack(rng.integers(0, top + 1, (shape[2], shape[1], shape[0])).astype(layout.dtype))
    vol = layout.unpack(base).copy()
    changed = rng.random(shape[2]) < 0.5
    vol[changed] = rng.integers(0, top + 1, vol[changed].shape)    # includes wrap-around differences
    new = layout.pack(vol)
    tiles, payload = Compressor(3).delta(base, new, layout)
    assert tiles == tuple(int(t) for t in np.flatnonzero([not np.array_equal(a, b) for a, b in zip(layout.unpack(base), vol)]))
    replica = base.copy()
    apply_delta(replica, layout, tiles, payload)
    assert np.array_equal(replica, new) and atlas_hash(replica) == atlas_hash(new)
    assert np.array_equal(decode_keyframe(Compressor(1).keyframe(new), layout), new)


def test_unchanged_atlas_gives_an_empty_delta():
    layout = AtlasLayout(8, 8, 4)
    a = np.full(layout.shape, 7, np.uint8)
    tiles, payload = Compressor().delta(a, a, layout)
    replica = a.copy()
    apply_delta(replica, layout, tiles, payload)
    assert tiles == () and np.array_equal(replica, a)


def test_hash_distinguishes_depth_and_content():
    a = np.zeros((2, 2), np.uint8)
    b = a.copy()
    b[1, 1] = 1
    assert atlas_hash(a) != atlas_hash(b) and len(atlas_hash(a)) == 16
    assert atlas_hash(np.zeros((2, 2), np.uint16)) != atlas_hash(a)


@pytest.mark.parametrize("case", ["tile out of range", "too few bytes", "too many bytes", "garbage", "trailing data"])
def test_bad_delta_payloads_leave_the_replica_untouched(case):
    layout = AtlasLayout(4, 2, 3)
    z = zstandard.ZstdCompressor()
    good = z.compress(b"\x01" * tile_bytes(layout))
    tiles, payload = {
        "tile out of range": ((3,), good),
        "too few bytes": ((0, 1), good),
        "too many bytes": ((0,), z.compress(b"\x01" * (2 * tile_bytes(layout)))),
        "garbage": ((0,), b"\x00\x01\x02\x03"),
        "trailing data": ((0,), good + b"\x00"),
    }[case]
    replica = np.zeros(layout.shape, np.uint8)
    with pytest.raises(messages.ProtocolError):
        apply_delta(replica, layout, tiles, payload)
    assert not replica.any()


def test_compression_level_is_validated():
    with pytest.raises(ValueError, match="zstd level"):
        Compressor(23)
